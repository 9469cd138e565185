"""Power: the two batteries, their monitor and the emergency stops.

Models the power monitoring and the stop flags of github
yukaitung/lgdxrobot2-mcu: 2025-11 (ee6cd89) main.c, which reads INA226-style
monitors over I2C; 2026-02 (bd51d53) power.c (the ADC) and estop.c. The
software stop is the `E` command (usbd_cdc_if.c). docs/FIRMWARE.md lists
every trap with file and line.

- 2025-11 power (main.c): voltages in 1.25 mV steps, currents in 1 mA
  steps; a current above 15 A is reported as 0. The hardware e-stop flag is
  the over-current stop only (there is no e-stop input): the average over a
  20-entry history of battery2 currents above 15 A, but the index wraps at
  10 (main.c:163), so half the history stays 0 and the real limit is a mean
  above 30 A over the last 10 samples (a firmware bug, modelled). The
  monitor reads one value per I2C transfer, round-robin over 4 values; we
  take `I2C_READ_TIME` per transfer (an estimate from the 100 kHz bus), so
  about 5 current samples per tick.
- 2026-02 power (power.c): voltages from a 12-bit ADC (0.00628571428 V per
  count), currents never measured (always 0); battery-low and the hardware
  e-stop (ADC e-stop input >= 2.8 V) are evaluated in the ADC callback that
  runs after each tick, so a frame reports what was sampled after the
  previous tick (the first frame reads 0 V). No over-current check.

The battery sag, the currents and the e-stop input's voltage are readings
of ours, described in the opening comment of firmware.py.
"""

from __future__ import annotations

from collections.abc import Callable

from mcu_bridge.protocol import McuPower

from .kinematics import f32
from .motors import CCR_MAX

# --- firmware constants (power.h, main.c) -----------------------------------
BATTERY_LOW_VOLTAGE = 12.0  # POWER_MINIMUM_VOLTAGE
OVERCURRENT_LIMIT = 15.0  # POWER_MAXIMUM_CURRENT (2025-11)
CURRENT_HISTORY_SIZE = 20  # actuator_battery_current_history_size (2025-11)
CURRENT_HISTORY_WRAP = 10  # the index's "% 10" (2025-11 bug)
INA_VOLTAGE_LSB = 0.00125  # V per count (2025-11 main.c)
INA_CURRENT_LSB = 0.001  # A per count (2025-11 main.c)
ADC_VOLTS_PER_COUNT = 0.00628571428  # VOLTAGE_PER_VALUE (2026-02 power.h)
ADC_MAX = 4095
ESTOP_VOLTAGE_THRESHOLD = 2.8  # 2026-02 power.h

# --- simulation constants (plausible, not from the firmware) ---------------
MOTOR_CURRENT_FULL_DUTY = 2.0  # A per motor at CCR 9599
DRIVER_IDLE_CURRENT = 0.08  # A, battery2, driver enabled
LOGIC_CURRENT = 0.42  # A, battery1
BATTERY1_RESISTANCE = 0.05  # ohm, voltage sag per amp
BATTERY2_RESISTANCE = 0.04
DEFAULT_BATTERY1_VOLTAGE = 12.4
DEFAULT_BATTERY2_VOLTAGE = 15.6
I2C_READ_TIME = 0.0005  # s per INA register read at 100 kHz (2025-11), estimated


class Power:
    """The batteries as the firmware samples them, and the stop flags.

    `adc` is the 2026-02 monitor (the ADC and the e-stop input), else the
    2025-11 INA monitors with the over-current stop; `noise(sigma)` disturbs
    the readings. Public state: `software_estop`, `hardware_estop` (the
    button, 2026-02), `estop_input_voltage` (2026-02, overrides the button),
    `battery_low_estop`, `overcurrent_estop` (2025-11's hardware flag),
    `battery1_voltage`/`battery2_voltage` (source voltages, before sag),
    `actuator_load` (extra battery2 amps, e.g. a stalled wheel), `current2`
    (the physical battery2 current), `battery1`/`battery2` (what the next
    frame reports).
    """

    def __init__(
        self,
        noise: Callable[[float], float],
        *,
        adc: bool,
        battery1_voltage: float,
        battery2_voltage: float,
        hardware_estop: bool,
    ) -> None:
        self._noise = noise
        self._adc = adc
        self.software_estop = False
        self.hardware_estop = hardware_estop  # the button (2026-02 input)
        self.estop_input_voltage: float | None = None
        self._hw_input_estop = False  # the ADC's verdict on the e-stop input
        self.battery_low_estop = False
        self.overcurrent_estop = False
        self.battery1_voltage = battery1_voltage
        self.battery2_voltage = battery2_voltage
        self.actuator_load = 0.0
        self.current2 = 0.0  # the physical battery2 current
        self._current_history = [0.0] * CURRENT_HISTORY_SIZE
        self._current_index = 0
        self.battery1 = McuPower(0.0, 0.0)
        self.battery2 = McuPower(0.0, 0.0)

    @property
    def emergency_stop(self) -> bool:
        """True while any stop holds the motor driver in standby."""
        return self.software_estop or self.hardware_flag or self.battery_low_estop

    @property
    def hardware_flag(self) -> bool:
        """The firmware's hardware_emergency_stop slot: the over-current stop
        on 2025-11 (main.c:171-174), the e-stop input on 2026-02 (power.c:29-36)."""
        return self.overcurrent_estop if not self._adc else self._hw_input_estop

    def _physical_current2(self, ccr: list[int]) -> float:
        enabled = not self.emergency_stop
        current = 0.0
        if enabled:
            current = DRIVER_IDLE_CURRENT + sum(MOTOR_CURRENT_FULL_DUTY * c / CCR_MAX for c in ccr)
            current += self._noise(0.01)
        return max(0.0, current + self.actuator_load)

    def sample(self, dt: float, ccr: list[int]) -> None:
        """The power monitor over dt seconds with the motors at these CCR
        values: 2025-11 INA over I2C, 2026-02 the ADC."""
        current2 = self.current2 = self._physical_current2(ccr)
        current1 = max(0.0, LOGIC_CURRENT + self._noise(0.005))
        v1 = self.battery1_voltage - BATTERY1_RESISTANCE * current1 + self._noise(0.002)
        v2 = self.battery2_voltage - BATTERY2_RESISTANCE * current2 + self._noise(0.002)
        if self._adc:
            # power.c:14-37; currents are never written (stay 0)
            def adc(volts: float) -> float:
                count = min(ADC_MAX, max(0, round(volts / ADC_VOLTS_PER_COUNT)))
                return f32(count * f32(ADC_VOLTS_PER_COUNT))

            b1, b2 = adc(v1), adc(v2)
            self.battery1 = McuPower(b1, 0.0)
            self.battery2 = McuPower(b2, 0.0)
            self.battery_low_estop = b2 < BATTERY_LOW_VOLTAGE
            estop_in = self.estop_input_voltage
            if estop_in is None:
                estop_in = ADC_MAX * ADC_VOLTS_PER_COUNT if self.hardware_estop else 0.0
            self._hw_input_estop = adc(estop_in) >= f32(ESTOP_VOLTAGE_THRESHOLD)
            return

        # 2025-11 main.c:132-190
        def ina(value: float, lsb: float) -> float:
            return f32(min(65535, max(0, round(value / lsb))) * lsb)

        c1 = ina(current1, INA_CURRENT_LSB)
        b1 = McuPower(ina(v1, INA_VOLTAGE_LSB), 0.0 if c1 > OVERCURRENT_LIMIT else c1)
        voltage2 = ina(v2, INA_VOLTAGE_LSB)
        self.battery_low_estop = voltage2 < BATTERY_LOW_VOLTAGE
        current = ina(current2, INA_CURRENT_LSB)
        samples = max(1, round(dt / (4 * I2C_READ_TIME)))
        history = self._current_history
        for _ in range(samples):
            history[self._current_index] = current
            self._current_index = (self._current_index + 1) % CURRENT_HISTORY_WRAP
        average = f32(sum(history) / CURRENT_HISTORY_SIZE)
        self.overcurrent_estop = average > OVERCURRENT_LIMIT
        self.battery1 = b1
        self.battery2 = McuPower(voltage2, 0.0 if current > OVERCURRENT_LIMIT else current)
