"""Golden vectors through the Python codec and the C reference codec (compiled with ``cc``), and
the generated files (C message layer, PROTOCOL.md tables) being up to date with the table."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_proto import generate, golden
from firmware_proto.codec import Decoder, encode, message_from_json, message_to_json
from firmware_proto.messages import BY_NAME, PROTOCOL_VERSION

VECTORS = golden.load()
C_DIR = Path(generate.__file__).resolve().parent / "c"


def test_there_are_vectors_for_every_message_type() -> None:
    assert {doc["type"] for _, _, doc in VECTORS} == set(BY_NAME)
    assert len(VECTORS) == len(golden.build())


def test_vectors_are_from_this_version() -> None:
    for name, _, doc in VECTORS:
        assert doc["version"] == PROTOCOL_VERSION, (
            f"vector {name} is from protocol {doc['version']:#06x}; the table changed: "
            "regenerate with python -m firmware_proto.golden and review the diff")


@pytest.mark.parametrize(("name", "wire", "doc"), VECTORS, ids=[v[0] for v in VECTORS])
def test_python_decodes_and_encodes_vector(name: str, wire: bytes, doc: dict) -> None:
    got = Decoder(raise_errors=True).feed(wire)
    assert len(got) == 1
    expected = {k: v for k, v in doc.items() if k != "version"}
    assert message_to_json(got[0]) == expected
    assert encode(message_from_json(doc)) == wire


@pytest.mark.parametrize("path", sorted(generate.outputs()), ids=lambda p: p.name)
def test_generated_files_are_current(path: Path) -> None:
    assert path.read_text() == generate.outputs()[path], (
        f"{path.name} is stale: run python -m firmware_proto.generate")


# --- the C codec ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (cc/gcc) on this machine to build firmware_proto/c")
    out = tmp_path_factory.mktemp("c") / "test_harness"
    cmd = [cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Wconversion", "-Wsign-conversion",
           "-Wshadow", "-Werror", "-O2", "-o", str(out),
           str(C_DIR / "test_harness.c"), str(C_DIR / "kf_proto.c"), str(C_DIR / "kf_messages.c")]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, f"C build failed:\n{res.stderr}"
    return out


def test_c_codec_uses_only_string_h_and_stdint_h() -> None:
    for name in ("kf_proto.h", "kf_proto.c", "kf_messages.h", "kf_messages.c"):
        text = (C_DIR / name).read_text()
        includes = {ln.split()[1] for ln in text.splitlines() if ln.startswith("#include")}
        assert includes <= {"<stdint.h>", "<string.h>", '"kf_messages.h"', '"kf_proto.h"'}, name
        assert "malloc(" not in text


def test_c_codec_links_against_nothing_but_memcpy_and_memset(harness: Path,
                                                              tmp_path: Path) -> None:
    nm = shutil.which("nm")
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if nm is None or cc is None:
        pytest.skip("needs nm and cc to list the codec's undefined symbols")
    undefined = set()
    for src in ("kf_proto.c", "kf_messages.c"):
        obj = tmp_path / (src + ".o")
        subprocess.run([cc, "-std=c99", "-O2", "-ffreestanding", "-c", "-o", str(obj),
                        str(C_DIR / src)], check=True, timeout=120)
        out = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True, check=True)
        undefined |= {ln.split()[-1] for ln in out.stdout.splitlines() if ln.strip()}
    defined = {"kf_pack", "kf_unpack", "kf_msg_struct_size"}
    assert undefined - defined <= {"memcpy", "memset"}, undefined


def _run(harness: Path, *args: str) -> str:
    res = subprocess.run([str(harness), *args], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, f"{args}: rc={res.returncode}\n{res.stdout}\n{res.stderr}"
    return res.stdout


def test_c_selftest(harness: Path) -> None:
    assert _run(harness, "selftest").strip() == "ok"


def _parse_c_decode(text: str) -> dict:
    out: dict = {"fields": {}, "items": []}
    for line in text.splitlines():
        word, _, rest = line.partition(" ")
        if word in ("version", "node", "seq"):
            out[word] = int(rest)
        elif word == "type":
            out["type"] = rest
        elif word == "field":
            name, _, val = rest.partition(" ")
            out["fields"][name] = val
        elif word == "item":
            i, name, val = rest.split(" ", 2)
            while len(out["items"]) <= int(i):
                out["items"].append({})
            out["items"][int(i)][name] = int(val)
    return out


@pytest.mark.parametrize(("name", "wire", "doc"), VECTORS, ids=[v[0] for v in VECTORS])
def test_c_decodes_vector(harness: Path, tmp_path: Path, name: str, wire: bytes, doc: dict) -> None:
    (tmp_path / "f.bin").write_bytes(wire)
    got = _parse_c_decode(_run(harness, "decode", str(tmp_path / "f.bin")))
    spec = BY_NAME[doc["type"]]
    assert (got["version"], got["type"], got["node"], got["seq"]) == (
        doc["version"], doc["type"], doc["node"], doc["seq"])
    for f in spec.fields:
        text, want = got["fields"][f.name], doc["fields"][f.name]
        if f.kind == "f32":
            assert np.float32(float(text)) == np.float32(want), f.name
        elif f.kind.startswith("str"):
            assert text == want, f.name
        else:
            assert int(text) == want, f.name
    assert got["items"] == doc.get("items", [])


@pytest.mark.parametrize(("name", "wire", "doc"), VECTORS, ids=[v[0] for v in VECTORS])
def test_c_encodes_vector(harness: Path, tmp_path: Path, name: str, wire: bytes, doc: dict) -> None:
    (tmp_path / "m.txt").write_text(golden.to_harness_text(doc))
    assert bytes.fromhex(_run(harness, "encode", str(tmp_path / "m.txt")).strip()) == wire


def test_c_and_python_stream_decoders_agree_on_a_damaged_stream(harness: Path,
                                                                  tmp_path: Path) -> None:
    """Same frames out and the same error counts from both decoders on one damaged stream."""
    rng = random.Random(1234)
    msgs = [message_from_json(doc) for _, _, doc in VECTORS]
    parts = []
    for i in range(3000):
        w = bytearray(encode(msgs[i % len(msgs)]))
        r = rng.random()
        if r < 0.05:  # bit flip
            k = rng.randrange(len(w))
            w[k] ^= 1 << rng.randrange(8)
        elif r < 0.08:  # lost byte
            del w[rng.randrange(len(w))]
        elif r < 0.10:  # burst of line noise
            w[rng.randrange(len(w)):] = bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
        elif r < 0.11:  # a node from another release
            w = bytearray(encode(msgs[i % len(msgs)], version=PROTOCOL_VERSION ^ 0x0F0F))
        elif r < 0.115:  # a long run without delimiter (noise on an idle line)
            w += bytes(rng.randrange(1, 256) for _ in range(900))
        parts.append(bytes(w))
    stream = b"".join(parts)
    (tmp_path / "s.bin").write_bytes(stream)
    c_out = _run(harness, "stream", str(tmp_path / "s.bin")).splitlines()
    d = Decoder()
    py_frames = []
    for i in range(0, len(stream), 777):
        py_frames += d.feed(stream[i:i + 777])
    assert [f"frame {m.type.name} {m.node} {m.seq}" for m in py_frames] == c_out[:-2]
    errors = c_out[-2].split()[1:]
    c_counts = {errors[i]: int(errors[i + 1]) for i in range(0, len(errors), 2)}
    assert c_counts == d.errors
    assert int(c_out[-1].split()[1]) == d.frames
    assert d.errors["crc"] > 50 and d.errors["version"] > 10 and d.errors["too_long"] > 3


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(st.binary(max_size=700), st.sampled_from([v[1] for v in VECTORS])),
                max_size=12))
def test_c_and_python_agree_on_arbitrary_bytes(harness: Path, tmp_path: Path,
                                               pieces: list[bytes]) -> None:
    stream = b"".join(pieces)
    path = tmp_path / "fuzz.bin"
    path.write_bytes(stream)
    c_out = _run(harness, "stream", str(path)).splitlines()
    d = Decoder()
    frames = d.feed(stream)
    assert [f"frame {m.type.name} {m.node} {m.seq}" for m in frames] == c_out[:-2]
    errors = c_out[-2].split()[1:]
    assert {errors[i]: int(errors[i + 1]) for i in range(0, len(errors), 2)} == d.errors
