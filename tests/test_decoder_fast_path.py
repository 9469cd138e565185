"""FrameDecoder.feed's fast path (one whole McuData frame per chunk, nothing
held back: the usual serial read at 100 Hz) gives exactly what the general
path gives: the same frames, counters, revision and held-back bytes, whatever
came before and after it in the stream."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcu_bridge.protocol import FrameDecoder, McuData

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


@given(st.lists(S.data_frames(), min_size=1, max_size=6))
@SETTINGS
def test_one_frame_per_read(frames):
    dec = FrameDecoder()
    whole = FrameDecoder().feed(b"".join(S.spec_pack(f) for f in frames))
    got = []
    for f in frames:
        got += dec.feed(S.spec_pack(f))
    # Per frame, a 116-byte frame right after a 188-byte one waits (the
    # documented tie-break) exactly as it does in one stream.
    assert got == whole[: len(got)]
    assert all(isinstance(f, McuData) for f in got)
