"""FrameDecoder.feed's fast path (one whole McuData frame per chunk, nothing
held back: the usual serial read at 100 Hz) gives exactly what the general
path gives: the same frames, counters, revision and held-back bytes, whatever
came before and after it in the stream."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcu_bridge.protocol import FrameDecoder

try:
    from . import streams as S
except ImportError:
    import streams as S

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def state(dec: FrameDecoder):
    return dict(dec.frames), dec.bytes_discarded, dec.resyncs, dec.revision, dec.buffered


def general(dec: FrameDecoder, chunk: bytes) -> list:
    """Feed through the general path: a held-back byte makes the fast path
    step aside, and feeding it alone first must not change what it means."""
    if not chunk:
        return dec.feed(chunk)
    return dec.feed(chunk[:1]) + dec.feed(chunk[1:])


@st.composite
def chunk_sequences(draw):
    """Chunks as a reader would get them: whole frames of both revisions,
    garbage, and pieces, in any order."""
    chunks = []
    for _ in range(draw(st.integers(1, 10))):
        kind = draw(st.sampled_from(["frame", "frame", "garbage", "split"]))
        frame = draw(S.frames())
        raw = S.spec_pack(frame)
        if kind == "frame":
            chunks.append(raw)
        elif kind == "garbage":
            chunks.append(draw(S.garbage))
        else:
            cut = draw(st.integers(1, len(raw) - 1))
            chunks += [raw[:cut], raw[cut:]]
    return chunks


@given(chunk_sequences())
@SETTINGS
def test_fast_path_is_the_general_path(chunks):
    fast, slow = FrameDecoder(), FrameDecoder()
    for chunk in chunks:
        assert fast.feed(chunk) == general(slow, chunk)
        assert state(fast) == state(slow)


class CountingDecoder(FrameDecoder):
    """A FrameDecoder that counts the general path's frame checks: the fast
    path makes none."""

    def __init__(self) -> None:
        super().__init__()
        self.general_checks = 0

    def _try(self, buf, p, n):
        self.general_checks += 1
        return super()._try(buf, p, n)


@given(st.sampled_from(["2025-11", "2026-02"]).flatmap(lambda rev: st.lists(S.data_frames(rev), min_size=1, max_size=6)))
@SETTINGS
def test_whole_frames_take_the_fast_path_and_come_out_whole(frames):
    """One whole McuData per read, one firmware revision (as the MCU sends
    them): every read gives its frame, the one the spec's packer packed,
    and all but the first 188-byte one (the layout is not known before it:
    a 188-byte frame can hold a 116-byte one's trailer) without the general
    path."""
    dec = CountingDecoder()
    general = []
    for f in frames:
        before = dec.general_checks
        assert dec.feed(S.spec_pack(f)) == [f]
        assert dec.buffered == 0
        general.append(dec.general_checks > before)
    first_general = frames[0].imu is not None
    assert general == [first_general] + [False] * (len(frames) - 1), "whole frames went the general way"
    assert dec.frames["D"] == len(frames) and dec.bytes_discarded == 0
    assert dec.revision == ("2026-02" if frames[0].imu is not None else "2025-11")


@given(st.lists(S.data_frames(), min_size=1, max_size=6))
@SETTINGS
def test_one_frame_per_read(frames):
    """Both revisions mixed, one frame per read: what one stream of the same
    bytes gives, frame for frame. A 116-byte frame right after a 188-byte
    one waits (the documented tie-break), in one stream as per read, and
    the next frame settles it; so only the last frame can still wait."""
    dec = FrameDecoder()
    whole = FrameDecoder().feed(b"".join(S.spec_pack(f) for f in frames))
    got = []
    for f in frames:
        got += dec.feed(S.spec_pack(f))
    assert got == whole
    waiting = 1 if dec.buffered else 0
    assert got == frames[: len(frames) - waiting]
    assert dec.buffered in (0, 116)
