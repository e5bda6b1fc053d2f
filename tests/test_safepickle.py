"""Hostile and malformed traj_data.pkl files (issue 17): every one refused with the project's error,
fast, and no payload ever runs; valid old- and new-numpy pickles still load."""

from __future__ import annotations

import os
import pickle
import struct
import time

import numpy as np
import pytest

from navwm.data import safepickle
from navwm.data.gnm import GNMFormatError, UnsafePickleError, parse_traj_data, safe_load_pickle


def _payload(marker) -> list[tuple[str, bytes]]:
    """(name, bytes) pickles that would touch `marker` (or worse) if anything in them ran."""
    cmd = f"touch {marker}"

    class Reduce:
        def __init__(self, fn, args):
            self.fn, self.args = fn, args

        def __reduce__(self):
            return self.fn, self.args

    import builtins
    import subprocess

    out = []
    for proto in (0, 2, 4, 5):
        out.append((f"os.system p{proto}", pickle.dumps(Reduce(os.system, (cmd,)), protocol=proto)))
        out.append((f"eval p{proto}", pickle.dumps(Reduce(builtins.eval, (f"__import__('os').system('{cmd}')",)), protocol=proto)))
    out.append(("exec", pickle.dumps(Reduce(builtins.exec, (f"import os; os.system('{cmd}')",)), protocol=2)))
    out.append(("subprocess", pickle.dumps(Reduce(subprocess.call, (["touch", str(marker)],)), protocol=4)))
    out.append(("getattr", pickle.dumps(Reduce(getattr, (Reduce(builtins.__import__, ("os",)), "system")), protocol=4)))
    out.append(("__import__", pickle.dumps(Reduce(builtins.__import__, ("os",)), protocol=4)))
    out.append(("open", pickle.dumps(Reduce(builtins.open, (str(marker), "w")), protocol=4)))
    out.append(("pickle.loads", pickle.dumps(Reduce(pickle.loads, (pickle.dumps(Reduce(os.system, (cmd,))),)), protocol=4)))
    out.append(("numpy.load", pickle.dumps(Reduce(np.load, (str(marker),)), protocol=4)))
    out.append(("complex position", pickle.dumps({"position": [[1 + 2j, 0.0]], "yaw": [0.0]}, protocol=4)))
    # Forged numpy dtypes: object, structured with an object field, strings, complex, datetime, void.
    for name, arr in (("object array", np.array([1, "a", None], dtype=object)),
                      ("structured object field", np.zeros(2, dtype=[("a", "f8"), ("b", "O")])),
                      ("structured", np.zeros(2, dtype=[("a", "f8"), ("b", "i4")])), ("unicode array", np.array(["ab"])),
                      ("bytes array", np.array([b"ab"])), ("complex array", np.array([1j, 2.0])),
                      ("datetime array", np.array(["2020-01-01"], dtype="M8[D]")), ("void array", np.zeros(2, "V8"))):  # fmt: skip
        for proto in (2, 5):
            out.append((f"{name} p{proto}", pickle.dumps({"position": arr, "yaw": np.zeros(1)}, protocol=proto)))
    # Raw opcode streams.
    raw = {
        "persid": b"\x80\x02P1\n.",
        "binpersid": b"\x80\x02K\x01Q.",
        "ext1": b"\x80\x02\x82\x01.",
        "ext2": b"\x80\x02\x83\x01\x00.",
        "ext4": b"\x80\x02\x84\x01\x00\x00\x00.",
        "inst": b"(ios\nsystem\nS'" + cmd.encode() + b"'\nt.",
        "obj": b"\x80\x02(cos\nsystem\nS'x'\no.",
        "newobj": b"\x80\x02cbuiltins\nobject\n)\x81.",
        "frozenset": b"\x80\x04(K\x01\x91.",
        "empty set": b"\x80\x04\x8f(K\x01\x90.",
        "next_buffer": b"\x80\x05\x97.",
        "readonly_buffer": b"\x80\x05C\x01a\x98.",
        "codec rot13": b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x05\x00\x00\x00rot13\x86R.",
        "codec unknown": b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x0b\x00\x00\x00no-such-one\x86R.",
        "dict key list": b"\x80\x02}](K\x01eK\x02s.",
        "truncated long4": b"\x80\x02\x8b\xff\xff\xff\x7f\x00",
        "empty": b"",
        "garbage": bytes(range(256)),
        "stack underflow": b"\x80\x02a.",
        "no stop": b"\x80\x02K\x01",
        "get missing memo": b"\x80\x02h\x05.",
        # 2e9 float64 elements announced over a handful of bytes (shape and data disagree)
        "array bomb": pickle.dumps({"position": np.zeros((1, 2)), "yaw": np.zeros(1)}, protocol=2).replace(
            struct.pack("<i", 1)[:1] + b"K\x02", b"J" + struct.pack("<i", 10**9) + b"K\x02", 1),
    }
    out += list(raw.items())
    # A valid pickle cut at many points.
    ok = pickle.dumps({"position": np.zeros((5, 2)), "yaw": np.zeros(5)}, protocol=4)
    out += [(f"truncated at {n}", ok[:n]) for n in (1, 5, 20, 40, len(ok) // 2, len(ok) - 1)]
    return out


def _laughs(depth: int = 9, width: int = 10) -> bytes:
    """Lists nested through the memo: `width`**`depth` leaves from a few hundred bytes."""
    b = bytearray(b"\x80\x02]q\x00K\x01a")  # memo 0 = [1]
    for i in range(1, depth + 1):
        b += b"]q" + bytes([i]) + b"(" + (b"h" + bytes([i - 1])) * width + b"e"
    b += b"0}q\x64(X\x08\x00\x00\x00positionh" + bytes([depth]) + b"X\x03\x00\x00\x00yawh" + bytes([depth]) + b"u."
    return bytes(b)


def test_hostile_corpus_is_refused_fast_and_runs_nothing(tmp_path):
    marker = tmp_path / "PAYLOAD_RAN"
    corpus = _payload(marker) + [("billion laughs", _laughs()), ("self reference", b"\x80\x02]q\x00h\x00a0}(X\x08\x00\x00\x00positionh\x00X\x03\x00\x00\x00yawh\x00u.")]
    assert len(corpus) >= 40
    refused = 0
    for name, data in corpus:
        f = tmp_path / "traj_data.pkl"
        f.write_bytes(data)
        t0 = time.perf_counter()
        with pytest.raises(GNMFormatError):
            parse_traj_data(safe_load_pickle(f), str(f))
        assert time.perf_counter() - t0 < 1.0, name
        refused += 1
    assert refused == len(corpus)
    assert not marker.exists(), "a payload ran"


def test_globals_and_dtypes_are_refused_as_unsafe(tmp_path):
    f = tmp_path / "x.pkl"
    f.write_bytes(pickle.dumps({"position": np.array([1, "a"], dtype=object)}, protocol=4))
    with pytest.raises(UnsafePickleError, match="dtype"):
        safe_load_pickle(f)
    f.write_bytes(b"\x80\x02cposix\nsystem\nX\x02\x00\x00\x00lsR.")
    with pytest.raises(UnsafePickleError, match="posix.system"):
        safe_load_pickle(f)


@pytest.mark.parametrize("proto", [0, 1, 2, 3, 4, 5])
@pytest.mark.parametrize("dtype", ["f8", "f4", ">f8", "i8", "u1", "?", "f2"])
def test_valid_pickles_of_every_protocol_and_dtype_load_exactly(proto, dtype):
    rng = np.random.default_rng(0)
    obj = {"position": (rng.random((7, 2)) * 10).astype(dtype), "yaw": np.asfortranarray((rng.random((7, 1)) * 3).astype(dtype)),
           "scalar": np.float64(2.5), "meta": ["a", 1, 2.0, None, True, (1, 2)], "nested": {"k": b"bytes"}}  # fmt: skip
    back = safepickle.loads(pickle.dumps(obj, protocol=proto))
    for k in ("position", "yaw"):
        assert back[k].dtype == obj[k].dtype and np.array_equal(back[k], obj[k])
    assert back["scalar"] == 2.5 and back["meta"] == obj["meta"] and back["nested"] == obj["nested"]


def test_old_numpy_pickles_with_numpy_core_paths_load():
    """numpy 1.x writes numpy.core.multiarray._reconstruct; numpy 2.x numpy._core: both read."""
    b = pickle.dumps({"position": np.arange(6.0).reshape(3, 2), "yaw": np.zeros(3)}, protocol=2)
    old = b.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    for data in (b, old):
        back = safepickle.loads(data)
        assert np.array_equal(back["position"], np.arange(6.0).reshape(3, 2))


def test_a_named_pipe_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "traj_data.pkl"
    os.mkfifo(fifo)
    t0 = time.perf_counter()
    with pytest.raises(GNMFormatError, match="regular file"):
        safe_load_pickle(fifo)
    assert time.perf_counter() - t0 < 1.0
