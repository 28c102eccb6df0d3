"""Damaged logs are named and the intact part is kept (`hil inspect`, `hil check` through the real
CLI), on logs this test writes itself with the bench's recorder (tests.test_analysis.build)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.test_analysis import build

N = 3000  # cycles: a few 1 MiB chunks


def limits(tmp_path: Path) -> str:
    """Limits the hand-built log meets (its deviations are synthetic, not the scenario's)."""
    p = tmp_path / "limits.yaml"
    p.write_text("- {key: frames.corrupt, op: '<=', value: 0}\n")
    return str(p)


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True,
                          timeout=300, check=False)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("logfile") / "good.mcap"
    build(path, n=N)
    return path


def chunks(path: Path):
    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    topics = {c.id: c.topic for c in s.channels.values()}
    return [(ci, sorted(topics[c] for c in ci.message_index_offsets))
            for ci in sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)]


def test_intact_log_has_no_integrity_key_and_passes(good, tmp_path):
    r = cli("inspect", "--json", str(good))
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["cycles"] == N and "integrity" not in rep
    r = cli("check", str(good), "--limits", limits(tmp_path))
    assert r.returncode == 0 and "1 passed, 0 failed" in r.stderr, r.stdout + r.stderr


def test_flipped_chunk_is_named_and_fails_check(good, tmp_path):
    # the per-frame channels' chunk that holds no columnar batch: the figures must stay whole
    all_chunks = chunks(good)
    assert len(all_chunks) > 1
    ci, topics = next(((c, t) for c, t in all_chunks if not any(x.startswith("/hil/packed/") for x in t)),
                      all_chunks[0])
    data = bytearray(good.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    for i in range(8):
        data[mid + i] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))

    r = cli("inspect", "--json", str(bad))
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    dmg = rep["integrity"]["damaged_chunks"]
    assert [d["offset"] for d in dmg] == [ci.chunk_start_offset] and rep["integrity"]["truncated"] is False
    assert dmg[0]["channels"] == topics and "/can/control" in dmg[0]["channels"]
    assert dmg[0]["start_s"] is not None and dmg[0]["end_s"] >= dmg[0]["start_s"]
    assert any("damaged chunk" in w for w in rep["warnings"])
    if not any(t.startswith("/hil/packed/") for t in topics):
        assert rep["cycles"] == N  # the figures of the rest: here, everything

    r = cli("inspect", str(bad))  # text: no traceback, the damage said
    assert r.returncode == 0 and "Traceback" not in r.stderr and "damaged chunk" in r.stdout
    r = cli("check", str(bad), "--limits", limits(tmp_path))
    assert r.returncode == 1 and "FAIL integrity.damaged_chunks" in r.stdout and "Traceback" not in r.stderr


def test_flipped_lz4_header_gives_no_traceback(good, tmp_path):
    ci, _ = chunks(good)[0]
    data = bytearray(good.read_bytes())
    for i in range(8):  # into the chunk's header and the start of its LZ4 frame
        data[ci.chunk_start_offset + 40 + i] ^= 0x5A
    bad = tmp_path / "header.mcap"
    bad.write_bytes(bytes(data))
    for args in (("inspect", str(bad)), ("inspect", "--json", str(bad)), ("check", str(bad))):
        r = cli(*args)
        assert "Traceback" not in r.stderr, r.stderr
        assert r.returncode != 0 or "damaged chunk" in r.stdout or "integrity" in r.stdout


def test_truncated_log_fails_check(good, tmp_path):
    cut = tmp_path / "cut.mcap"
    raw = good.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    r = cli("inspect", "--json", str(cut))
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["integrity"]["truncated"] is True and 0 < rep["cycles"] < N
    r = cli("check", str(cut), "--limits", limits(tmp_path))
    assert r.returncode == 1
    assert "FAIL integrity.truncated" in r.stdout and f"of the scenario's {N} cycles" in r.stdout


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\n", b"not a log\n" * 20])
def test_empty_or_unreadable_file_is_one_line(tmp_path, content):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    for cmd in ("inspect", "check"):
        r = cli(cmd, str(p))
        assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("hil: error: "), r.stderr
    r = cli("--debug", "inspect", str(p))
    assert r.returncode != 0
