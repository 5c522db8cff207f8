"""Replay of damaged session logs: the live result, or a refusal with a clear message and a non-zero
status; never an exception, never another result with status 0 (issue 11, item 6)."""

from __future__ import annotations

import contextlib
import io
import json
import random
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tuner_host.cli import main

STREAM = " 281#"  # node 1's velocity stream in the candump -L log
SDO = (" 601#", " 581#")
ENABLE_REQUEST = " 601#2F20210101"  # 0x2120 sub 1 = 1: the stream on
DISABLE_REQUEST = " 601#2F20210100"  # 0x2120 sub 1 = 0: the stream off
STREAM_WRITTEN = " 581#60202101"  # the drive's answer to a write of 0x2120 sub 1
# what a refusal names: the thing that was found
REASONS = re.compile(
    r"incomplete|SDO frames out of order or missing|samples lost|is not what the session wrote|"
    r"verification|no measurement|no complete measurement|no stream frame|analysis failed"
)


@pytest.fixture(scope="module")
def base(montech_session) -> tuple[dict, list[str]]:
    """The live report (as report.json holds it) and the lines of its session log."""
    report = json.loads((montech_session.folder / "report.json").read_text())
    return report, montech_session.log.read_text().splitlines(keepends=True)


def replay_lines(lines: list[str], path: Path) -> tuple[int, str, str]:
    """`servo-tune replay --json` of the lines: (status, stdout, stderr); an exception fails the test."""
    path.write_text("".join(lines))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["replay", str(path), "--json"])
    return code, out.getvalue(), err.getvalue()


def assert_live_or_refused(
    code: int, out: str, err: str, live: dict, exact: bool = True, damage: str = ""
) -> dict | None:
    """Status 0 with the live outcome and result (bit for bit, or as the drive holds them with
    `exact` False), or status 2 with a message that names what was found."""
    if code == 0:
        replayed = json.loads(out)
        assert replayed["outcome"] == live["outcome"], damage
        if exact:
            assert replayed["result"] == live["result"], damage
        else:
            assert_same_in_drive(replayed["result"], live["result"])
        return replayed
    assert code == 2, (damage, code, err)
    assert "servo-tune: error:" in err and REASONS.search(err), (damage, err)
    return None


def assert_same_in_drive(result: dict, live: dict) -> None:
    """Kp, Tn and the filters equal as REAL32 values (what the session wrote to the drive)."""
    for name in ("Kp", "Tn"):
        assert np.float32(result[name]) == np.float32(live[name])
    assert [f["type"] for f in result["filters"]] == [f["type"] for f in live["filters"]]
    for mine, theirs in zip(result["filters"], live["filters"], strict=True):
        assert {k: np.float32(v) for k, v in mine.items() if k != "type"} == {
            k: np.float32(v) for k, v in theirs.items() if k != "type"
        }


def rows(lines: list[str], marker: str | tuple[str, ...]) -> list[int]:
    return [i for i, line in enumerate(lines) if any(m in line for m in np.atleast_1d(marker))]


def windows(lines: list[str]) -> list[tuple[int, int]]:
    """(first, last) line index of each stream window: from the stream-on request to the stream-off answer."""
    found = []
    for start in rows(lines, ENABLE_REQUEST):
        off = start + rows(lines[start:], DISABLE_REQUEST)[0]
        found.append((start, off + rows(lines[off:], STREAM_WRITTEN)[0]))
    return found


def longest_windows(lines: list[str]) -> list[tuple[int, int]]:
    """The PRBS windows of the final measurement length (open loop and verifications)."""
    spans = windows(lines)
    longest = max(b - a for a, b in spans)
    return [(a, b) for a, b in spans if b - a > 0.9 * longest]


# ------------------------------------------------------------------------------------ the property
KINDS = ("swap", "duplicate", "drop", "cut", "shuffle_block", "reverse_block", "shuffle", "reverse")
LOSING = ("drop", "cut")  # damage that removes frames: the result can only equal the live one as REAL32


@st.composite
def damage(draw) -> tuple:
    kind = draw(st.sampled_from(KINDS))
    target = draw(st.sampled_from(("stream", "any")))
    count = draw(st.sampled_from((1, 2, 5, 40)))
    positions = draw(st.lists(st.floats(0, 1, exclude_max=True), min_size=count, max_size=count))
    width = draw(st.integers(2, 300))
    seed = draw(st.integers(0, 2**32 - 1))
    return kind, target, positions, width, seed


def damaged(
    lines: list[str], kind: str, target: str, positions: list[float], width: int, seed: int
) -> list[str]:
    out = list(lines)
    pool = rows(out, STREAM) if target == "stream" else list(range(len(out) - 1))
    picked = sorted({pool[int(p * len(pool))] for p in positions}, reverse=True)
    rng = random.Random(seed)
    if kind == "swap":
        for i in picked:
            if i + 1 < len(out):
                out[i], out[i + 1] = out[i + 1], out[i]
    elif kind == "duplicate":
        for i in picked:
            out.insert(i + 1, out[i])
    elif kind == "drop":
        for i in picked:
            del out[i]
    elif kind == "cut":
        i = picked[-1]
        out = out[:i] + [out[i][: rng.randrange(len(out[i]))]]  # through a line
    elif kind in ("shuffle_block", "reverse_block"):
        i = picked[-1]
        block = out[i : i + width]
        if kind == "shuffle_block":
            rng.shuffle(block)
        else:
            block.reverse()
        out[i : i + width] = block
    elif kind == "shuffle":
        rng.shuffle(out)
    else:
        out.reverse()
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(damage())
def test_a_damaged_log_replays_to_the_live_result_or_is_refused(base, tmp_path_factory, damage):
    live, lines = base
    kind, *_ = damage
    code, out, err = replay_lines(damaged(lines, *damage), tmp_path_factory.mktemp("damaged") / "d.log")
    assert_live_or_refused(code, out, err, live, exact=kind not in LOSING, damage=repr(damage))


# ------------------------------------------------------------------------- each case of the issue
def test_one_swapped_pair_of_stream_frames_is_put_back(base, tmp_path):
    """A swap in the middle of the open-loop measurement: before, "16384 samples lost (84 %)" and
    other gains with status 0; now the live result, the repair named."""
    live, lines = base
    first, last = longest_windows(lines)[0]
    i = rows(lines[first:last], STREAM)[len(rows(lines[first:last], STREAM)) // 2] + first
    lines = list(lines)
    lines[i], lines[i + 1] = lines[i + 1], lines[i]
    code, out, err = replay_lines(lines, tmp_path / "swap.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"] and replayed["outcome"] == live["outcome"]
    assert replayed["measurement"]["lost_samples"] == live["measurement"]["lost_samples"]
    assert any("1 stream frames put back in tick order" in m for m in replayed["messages"])


def test_swaps_spread_over_the_log_give_the_live_gains(base, tmp_path):
    """A swap in every stream window (the issue: Kp off by up to +78 %, still "tuned")."""
    live, lines = base
    lines = list(lines)
    spans = windows(lines)
    for first, last in spans:
        stream = rows(lines[first:last], STREAM)
        if len(stream) > 4:
            i = first + stream[len(stream) // 3]
            lines[i], lines[i + 1] = lines[i + 1], lines[i]
    code, out, err = replay_lines(lines, tmp_path / "swaps.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"] and replayed["outcome"] == "tuned"
    assert sum(m["reordered"] for m in replayed["replay"]["measurements"]) >= len(longest_windows(lines))


def test_a_duplicated_stream_frame_is_dropped(base, tmp_path):
    """Before: the whole replay failed with no report."""
    live, lines = base
    first, last = longest_windows(lines)[0]
    i = first + rows(lines[first:last], STREAM)[100]
    code, out, err = replay_lines([*lines[: i + 1], lines[i], *lines[i + 1 :]], tmp_path / "dup.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"]
    assert any("1 duplicate stream frames dropped" in m for m in replayed["messages"])


@pytest.mark.parametrize("order", ["shuffled", "reversed"])
def test_a_shuffled_or_reversed_log_is_refused(base, tmp_path, order):
    """Before: an uncaught ObjectDictionaryError."""
    _, lines = base
    lines = list(lines)
    if order == "shuffled":
        random.Random(3).shuffle(lines)
    else:
        lines.reverse()
    code, _, err = replay_lines(lines, tmp_path / f"{order}.log")
    assert code == 2
    assert re.search(
        r"no complete measurement of a tuning session \(node 1: \d+ SDO frames out of order", err
    )


def test_a_log_cut_mid_session_is_incomplete(base, tmp_path):
    """Before: outcome "dry_run", status 0."""
    _, lines = base
    first, last = longest_windows(lines)[-1]  # inside the verification
    code, out, err = replay_lines(lines[: (first + last) // 2], tmp_path / "cut.log")
    assert code == 2 and not out
    assert "incomplete" in err and "commit or abort (the log ends first)" in err
    assert f"the end of the measurement whose stream was enabled on line {first + 1}" in err


def test_a_lossy_measurement_without_repeat_is_refused(base, tmp_path):
    """8 % of the open loop's stream frames missing: the live session would have measured again."""
    _, lines = base
    first, last = longest_windows(lines)[0]
    stream = rows(lines[first:last], STREAM)
    gone = {first + i for i in stream[200 : 200 + len(stream) * 8 // 100]}
    code, _, err = replay_lines([x for k, x in enumerate(lines) if k not in gone], tmp_path / "lossy.log")
    assert code == 2
    assert re.search(r"samples lost \(\d+\.\d %, more than 5 %\), and the log shows no repeat", err)


def test_a_lossy_measurement_measured_again_is_skipped_as_live(base, tmp_path):
    """The live rule (procedure.lost_too_much, MEASUREMENT_RETRIES): a capture that lost too much is
    measured again with the same settings; the replay skips it and uses the repeat, as live."""
    live, lines = base
    first, last = longest_windows(lines)[0]  # the open loop, from stream on to stream off
    stream = rows(lines[first:last], STREAM)
    middle = len(stream) // 2  # inside the measurement however long the stream ran before the excitation
    gone = {first + i for i in stream[middle - 500 : middle + 500]}
    lossy = [x for k, x in enumerate(lines[first : last + 1], start=first) if k not in gone]
    code, out, err = replay_lines([*lines[:first], *lossy, *lines[first:]], tmp_path / "repeated.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"]
    skipped = [m for m in replayed["replay"]["measurements"] if m["skipped"]]
    assert len(skipped) == 1 and skipped[0]["lost"] == 1000 and "measured again" in skipped[0]["skipped"]


def test_a_dropped_sdo_frame_is_refused_with_its_line(base, tmp_path):
    _, lines = base
    first, _ = longest_windows(lines)[0]
    i = rows(lines[:first], SDO)[-3]
    code, _, err = replay_lines([*lines[:i], *lines[i + 1 :]], tmp_path / "sdo.log")
    assert code == 2
    assert re.search(r"1 SDO frames out of order or missing \(line \d+: SDO", err)


def test_a_design_other_than_the_one_written_is_refused(base, tmp_path):
    """The open loop's excitation amplitude changed in the log: the FRF and the design differ from the
    session's; the check against what the session wrote to the drive refuses it."""
    _, lines = base
    first, last = longest_windows(lines)[0]
    # the velocity error e (bits 16-39) of the open loop's frames, scaled by 1.5
    out = list(lines)
    for k in rows(lines[first:last], STREAM):
        head, data = out[first + k].rsplit("#", 1)
        raw = bytearray.fromhex(data.split()[0])
        e = int.from_bytes(raw[2:5], "little", signed=True)
        raw[2:5] = int(e * 1.5).to_bytes(3, "little", signed=True)
        out[first + k] = f"{head}#{raw.hex().upper()}{data[16:]}"
    code, _, err = replay_lines(out, tmp_path / "other.log")
    assert code == 2
    assert "is not what the session wrote before verification 1" in err


def test_a_stray_frame_on_the_stream_id_is_left_out_as_live(base, tmp_path):
    """Another sender's frame on 0x281 in the open loop, its counter 8000 ticks off: the live capture
    leaves it out (capture.CounterProgression), and so does the replay: the live result."""
    live, lines = base
    first, last = longest_windows(lines)[0]
    i = first + rows(lines[first:last], STREAM)[3000]
    head, data = lines[i].rsplit("#", 1)
    counter = ((int(data[0:2], 16) | int(data[2:4], 16) << 8) + 8000) % 16384
    stray = f"{head}#{counter & 0xFF:02X}{counter >> 8:02X}000000000000 R\n"
    code, out, err = replay_lines([*lines[: i + 1], stray, *lines[i + 1 :]], tmp_path / "stray.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"]
    assert any("1 stream frames left out" in m for m in replayed["messages"])


def test_a_repeated_sdo_request_is_dropped_as_a_retry(base, tmp_path):
    """The client's retry of a request (the same frame again before the answer): one transfer, named."""
    live, lines = base
    first, _ = longest_windows(lines)[0]
    i = rows(lines[:first], " 601#")[-1]
    code, out, err = replay_lines([*lines[: i + 1], lines[i], *lines[i + 1 :]], tmp_path / "retry.log")
    assert code == 0, err
    replayed = json.loads(out)
    assert replayed["result"] == live["result"]
    assert "replay: 1 repeated SDO frames dropped (copies or retries)" in replayed["messages"]


def test_a_measurement_with_all_its_stream_frames_missing_is_refused(base, tmp_path):
    """Every stream frame of the open loop missing (a candump filter, a drop): the window stays a
    measurement and is refused, instead of vanishing and letting an earlier one stand in for it."""
    _, lines = base
    first, last = longest_windows(lines)[0]
    gone = {first + i for i in rows(lines[first:last], STREAM)}
    code, _, err = replay_lines([x for k, x in enumerate(lines) if k not in gone], tmp_path / "empty.log")
    assert code == 2
    assert "holds no stream frame" in err


def _ending(lines: list[str], requests: list[str]) -> list[str]:
    """SDO writes to node 1 (request data, the drive's answer made from it) after the last line."""
    stamp = float(lines[-1].split(")")[0].lstrip("("))
    channel = lines[-1].split()[1]
    out = []
    for k, request in enumerate(requests):
        answer = "60" + request[2:8] + "00000000"
        out.append(f"({stamp + 0.001 * (2 * k + 1):.6f}) {channel} 601#{request}\n")
        out.append(f"({stamp + 0.001 * (2 * k + 2):.6f}) {channel} 581#{answer}\n")
    return out


STOP_EXCITATION, STREAM_OFF = "2F10210100000000", "2F20210100000000"
ZERO_VELOCITY, DISABLE, ABORT = "23FF600000000000", "2B40600000000000", "2F00210103000000"


@pytest.mark.parametrize(
    ("ending", "code", "outcome"),
    [
        ([STOP_EXCITATION, STREAM_OFF, ZERO_VELOCITY, DISABLE, ABORT], 0, "dry_run"),  # the session's own end
        ([STOP_EXCITATION, STREAM_OFF, DISABLE, ABORT], 3, "rolled_back"),  # a rollback (Ctrl-C, a fault)
    ],
)
def test_a_session_aborted_after_its_measurement_is_a_dry_run_only_if_it_ended_as_one(
    base, tmp_path, ending, code, outcome
):
    """A live tuning interrupted after its open-loop measurement (before any write) ended "tuning
    failed", status 3: the replay must not call it a dry run with status 0."""
    _, lines = base
    _, last = longest_windows(lines)[0]  # the open loop's stream-off answer
    log = [*lines[: last + 1], *_ending(lines[: last + 1], ending)]
    status, out, err = replay_lines(log, tmp_path / f"{outcome}.log")
    assert status == code, err
    assert json.loads(out)["outcome"] == outcome
