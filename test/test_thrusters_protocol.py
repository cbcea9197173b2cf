"""Host <-> STM32 frame protocol: hand-decoded frames, CRC check value, every corruption."""

from __future__ import annotations

import random
import struct

import pytest

from bsr_thrusters.protocol import (
    CommandFrame,
    Fault,
    FrameDecoder,
    MsgType,
    ProtocolError,
    StatusFrame,
    crc16_ccitt_false,
    encode,
)


def crc_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final XOR."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


# A command frame written out by hand:
#   a5 5a            SOF
#   22               LEN = 34 payload bytes
#   01               TYPE command
#   02 01            SEQ 0x0102 = 258
#   dc 05 6c 07 4c 04 f5 05       pulses 1500, 1900, 1100, 1525 us
#   28 23 6c ee 00 00 (unit 1)    servos 90.00, -45.00, 0 deg
#   00 00 x 6 (units 2, 3)
#   00 00 00 00 ff ff (unit 4)    0, 0, -0.01 deg
#   01               armed
#   00               flags
#   bc 3c            CRC 0x3CBC over 22 .. 00
HAND_COMMAND = bytes.fromhex(
    "a55a" "22" "01" "0201"
    "dc05" "6c07" "4c04" "f505"
    "2823" "6cee" "0000"
    "0000" "0000" "0000"
    "0000" "0000" "0000"
    "0000" "0000" "ffff"
    "01" "00"
    "bc3c"
)

# A status frame written out by hand (58-byte payload):
HAND_STATUS = bytes.fromhex(
    "a55a" "3a" "81" "0700"          # SOF, LEN 58, TYPE status, SEQ 7
    "0201"                            # last accepted command seq 0x0102
    "0c00"                            # faults PULSE_CLAMPED | RX_ERRORS
    "01" "00"                         # armed, reserved
    "dc05" "6c07" "4c04" "f505"       # pulses out
    "05000000" "02000000" "01000000"  # rx_good 5, rx_bad_crc 2, rx_bad_length 1
    "00000000" "00000000" "00000000"  # bad_type, bad_value, duplicate
    "00000000" "00000000" "00000000"  # stale, lost, discarded_bytes
    "03000000"                        # watchdog_trips 3
    "40e20100"                        # uptime 123456 ms
    "b92c"                            # CRC 0x2CB9
)


def make_command(seq: int, k: int = 0) -> CommandFrame:
    # pulses and servos chosen so no frame carries the SOF pair inside its payload
    pulses = tuple(1100 + (seq * 7 + i * 101 + k) % 800 for i in range(4))
    servos = tuple(((seq + i) % 200) - 100 for i in range(12))
    return CommandFrame(seq & 0xFFFF, pulses, servos, armed=bool(seq % 2))


def test_crc_check_value_and_reference():
    assert crc_reference(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    rng = random.Random(5)
    for n in (0, 1, 2, 33, 64, 300):
        data = bytes(rng.getrandbits(8) for _ in range(n))
        assert crc16_ccitt_false(data) == crc_reference(data)
    assert crc_reference(HAND_COMMAND[2:-2]) == 0x3CBC
    assert crc_reference(HAND_STATUS[2:-2]) == 0x2CB9


def test_hand_decoded_command_frame():
    (frame,) = FrameDecoder.for_mcu().feed(HAND_COMMAND)
    assert frame == CommandFrame(
        seq=258, pulses_us=(1500, 1900, 1100, 1525),
        servo_cdeg=(9000, -4500, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1), armed=True)
    assert frame.servo_deg[:2] == (90.0, -45.0) and frame.servo_deg[-1] == -0.01
    assert encode(frame) == HAND_COMMAND
    assert len(HAND_COMMAND) == 42


def test_hand_decoded_status_frame():
    (frame,) = FrameDecoder.for_host().feed(HAND_STATUS)
    assert isinstance(frame, StatusFrame)
    assert (frame.seq, frame.last_seq, frame.armed) == (7, 258, True)
    assert frame.faults == Fault.PULSE_CLAMPED | Fault.RX_ERRORS
    assert frame.pulses_us == (1500, 1900, 1100, 1525)
    assert (frame.rx_good, frame.rx_bad_crc, frame.rx_bad_length) == (5, 2, 1)
    assert (frame.watchdog_trips, frame.uptime_ms) == (3, 123456)
    assert encode(frame) == HAND_STATUS
    assert len(HAND_STATUS) == 66


def test_encode_refuses_out_of_range_fields():
    with pytest.raises(ProtocolError, match="pulses_us = 3000"):
        CommandFrame(1, (1500, 3000, 1500, 1500))
    with pytest.raises(ProtocolError, match="seq = 70000"):
        CommandFrame(70000, (1500,) * 4)
    with pytest.raises(ProtocolError, match="servo_cdeg = 18001"):
        CommandFrame(1, (1500,) * 4, (18001,) + (0,) * 11)
    with pytest.raises(ProtocolError, match="4 elements"):
        CommandFrame(1, (1500,) * 3)
    with pytest.raises(ProtocolError, match="integers"):
        CommandFrame(1, (1500.0, 1500, 1500, 1500))
    with pytest.raises(ProtocolError, match="finite"):
        CommandFrame.servo_from_deg([float("nan")])


@pytest.mark.parametrize("side", ["mcu", "host"])
def test_every_single_bit_flip_is_rejected_and_counted(side):
    if side == "mcu":
        bad_src, good_src = make_command(10), make_command(11)
        new = FrameDecoder.for_mcu
    else:
        bad_src = StatusFrame(10, 3, Fault.NONE, True, (1500,) * 4, rx_good=9)
        good_src = StatusFrame(11, 4, Fault.NONE, True, (1510,) * 4, rx_good=10)
        new = FrameDecoder.for_host
    raw, good = encode(bad_src), encode(good_src)
    for bit in range(len(raw) * 8):
        bad = bytearray(raw)
        bad[bit // 8] ^= 1 << (bit % 8)
        dec = new()
        frames = dec.feed(bytes(bad) + good)
        assert frames == [good_src], f"bit {bit}"
        c = dec.counters
        byte = bit // 8
        if byte < 2:        # SOF broken: not a candidate at all, bytes dropped
            assert c.rejected == 0 and c.discarded_bytes == len(raw)
        elif byte == 2:     # LEN
            assert c.bad_length == 1 and c.rejected == 1
        elif byte == 3:     # TYPE
            assert c.bad_type == 1 and c.rejected == 1
        else:               # SEQ, payload or CRC: CRC-16 catches every single-bit error
            assert c.bad_crc == 1 and c.rejected == 1
        assert c.discarded_bytes == len(raw)
        assert c.good == 1 and dec.buffered == 0


def test_truncated_frames():
    a, b = make_command(20), make_command(21)
    raw, good = encode(a), encode(b)
    for k in range(1, len(raw)):
        dec = FrameDecoder.for_mcu()
        # the truncated frame, then (possibly much later) the next good frame byte by byte
        out = dec.feed(raw[:k])
        assert out == []
        for byte in good:
            out += dec.feed(bytes([byte]))
        assert out == [b], f"cut at {k}"
        assert dec.counters.rejected == (0 if k == 1 else 1), f"cut at {k}"
        assert dec.counters.discarded_bytes == k


def test_duplicates_stale_lost_wrap_and_restart():
    dec = FrameDecoder.for_mcu()
    seqs = [65533, 65534, 65534, 65535, 0, 3, 2, 4]
    got = []
    for s in seqs:
        got += [f.seq for f in dec.feed(encode(make_command(s)))]
    assert got == [65533, 65534, 65535, 0, 3, 4]
    c = dec.counters
    assert (c.duplicate, c.stale, c.lost, c.good) == (1, 1, 2, 6)
    # a restarted sender (sequence far behind): the third such frame in a row is accepted
    got = [f.seq for s in (5000, 0, 1, 2, 3) for f in dec.feed(encode(make_command(s)))]
    assert got == [5000, 2, 3]
    assert (c.stale, c.resync, c.lost) == (3, 1, 2 + 4995)
    dec.reset_sequence()
    assert [f.seq for f in dec.feed(encode(make_command(7)))] == [7]


def _with_crc(body: bytes) -> bytes:
    return b"\xa5\x5a" + body + struct.pack("<H", crc_reference(body))


def test_crc_valid_but_malformed_payloads():
    base = bytearray(HAND_COMMAND[2:-2])
    cases = {}
    armed2 = bytearray(base)
    armed2[-2] = 2
    cases["armed byte 2"] = armed2
    flags = bytearray(base)
    flags[-1] = 0x80
    cases["reserved flags"] = flags
    pulse = bytearray(base)
    pulse[4:6] = struct.pack("<H", 3000)
    cases["pulse 3000 us"] = pulse
    servo = bytearray(base)
    servo[12:14] = struct.pack("<h", -18001)
    cases["servo -180.01 deg"] = servo
    for what, body in cases.items():
        dec = FrameDecoder.for_mcu()
        nxt = encode(make_command(300))
        assert dec.feed(_with_crc(bytes(body)) + nxt) == [make_command(300)], what
        assert dec.counters.bad_value == 1 and dec.counters.rejected == 1, what
    # CRC-valid frame with a wrong LEN for its type, and a status sent to the MCU
    short = bytes([33]) + bytes(base[1:-1])
    dec = FrameDecoder.for_mcu()
    assert dec.feed(_with_crc(short)) == []
    assert dec.counters.bad_length == 1
    dec = FrameDecoder.for_mcu()
    assert dec.feed(HAND_STATUS + HAND_COMMAND) == [CommandFrame(
        258, (1500, 1900, 1100, 1525), (9000, -4500) + (0,) * 9 + (-1,), True)]
    assert dec.counters.bad_type == 1


@pytest.mark.parametrize("side", ["mcu", "host"])
def test_one_megabyte_of_garbage_and_damaged_frames(side):
    rng = random.Random(2024 if side == "mcu" else 99)
    if side == "mcu":
        dec = FrameDecoder.for_mcu()

        def frame(s):
            return make_command(s, k=rng.randrange(1000))
    else:
        dec = FrameDecoder.for_host()

        def frame(s):
            return StatusFrame(s, rng.randrange(65536), Fault(rng.randrange(16)),
                               bool(rng.getrandbits(1)), tuple(rng.randrange(1100, 1901)
                                                                for _ in range(4)),
                               rx_good=rng.randrange(2**32), uptime_ms=rng.randrange(2**32))
    stream = bytearray()
    sent: list = []
    damaged = duplicates = 0
    seq = 0
    garbage_total = 0
    while garbage_total < (1 << 20):
        n = rng.randrange(0, 600)
        stream += rng.randbytes(n)
        garbage_total += n
        f = frame(seq)
        raw = encode(f)
        kind = rng.randrange(4)
        if kind == 1:          # bit flips in a copy with the same sequence number
            bad = bytearray(encode(frame(seq)))
            # 1..3 distinct bits (keep SOF so it is a candidate)
            for bit in rng.sample(range(16, 8 * len(bad)), rng.randrange(1, 4)):
                bad[bit // 8] ^= 1 << (bit % 8)
            stream += bad
            damaged += 1
        elif kind == 2:        # truncated copy
            stream += encode(frame(seq))[: rng.randrange(2, len(raw))]
            damaged += 1
        stream += raw
        sent.append(f)
        if kind == 3:          # duplicated
            stream += raw
            duplicates += 1
        seq = (seq + rng.randrange(1, 3)) & 0xFFFF  # sometimes one lost
    got: list = []
    view = memoryview(bytes(stream))
    i = 0
    while i < len(view):
        step = rng.choice((1, 7, 64, 500, 4096))
        got += dec.feed(view[i:i + step])
        i += step
    c = dec.counters
    # zero bad frames accepted, and back in sync on every good frame
    assert got == sent
    assert c.good == len(sent)
    assert c.duplicate == duplicates
    assert c.bad_crc + c.bad_length + c.bad_type + c.bad_value >= damaged
    assert c.stale == 0
    # every byte is accounted for: delivered + duplicate frames + discarded + still buffered
    frame_len = len(encode(sent[0]))
    assert (c.good + c.duplicate) * frame_len + c.discarded_bytes + dec.buffered == len(stream)
    gaps = [((b.seq - a.seq) & 0xFFFF) - 1 for a, b in zip(sent[:-1], sent[1:], strict=True)]
    assert c.lost == sum(gaps)
    assert len(sent) > 3000


def test_msg_types_are_fixed():
    assert MsgType.COMMAND == 0x01 and MsgType.STATUS == 0x81
