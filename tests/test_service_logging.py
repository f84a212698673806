"""Service diagnostics go through `logging` (bus/log.py): `NAME: message` lines, below ERROR on
standard output, ERROR on standard error; under journald ($JOURNAL_STREAM names the stream) each
line carries its syslog priority `<N>`, otherwise none."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from driftgate.bus import log

EMIT = textwrap.dedent(
    """
    from driftgate.bus import log
    log.get("gateway").warning("a put of %s held the caller %.1f ms", "control/command", 7.0)
    log.get("gateway").info("CAN socketcan/can0, wall clock")
    log.get("controller").error("fatal error in a callback: boom\\nTraceback line")
    log.error_line("config x.toml: unknown field `bogus`")
    """
)


def _emit(tmp_path, journal: str | None, same_file: bool = False) -> tuple[str, str]:
    """Run EMIT with stdout and stderr in files; `journal`: "stdout" / "stderr" / None = which one
    $JOURNAL_STREAM names (systemd names the one connected to journald)."""
    out_p, err_p = tmp_path / "out.txt", tmp_path / ("out.txt" if same_file else "err.txt")
    out = open(out_p, "wb")
    err = out if same_file else open(err_p, "wb")
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    env.pop("DRIFTGATE_LOG_LEVEL", None)
    if journal is not None:
        st = os.fstat((out if journal == "stdout" else err).fileno())
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
    try:
        r = subprocess.run([sys.executable, "-c", EMIT], stdout=out, stderr=err, env=env, timeout=120)
    finally:
        out.close()
        if err is not out:
            err.close()
    assert r.returncode == 0
    return out_p.read_text(), ("" if same_file else err_p.read_text())


def test_plain_lines_without_journald(tmp_path):
    out, err = _emit(tmp_path, None)
    assert out.splitlines() == ["gateway: a put of control/command held the caller 7.0 ms",
                                "gateway: CAN socketcan/can0, wall clock"]
    assert err.splitlines() == ["controller: fatal error in a callback: boom", "Traceback line",
                                "driftgate: error: config x.toml: unknown field `bogus`"]
    assert "<" not in out + err


def test_syslog_priority_prefix_on_the_journal_stream(tmp_path):
    out, err = _emit(tmp_path, "stdout")  # stdout is journald's, stderr a file
    assert out.splitlines() == ["<4>gateway: a put of control/command held the caller 7.0 ms",
                                "<6>gateway: CAN socketcan/can0, wall clock"]
    assert not err.startswith("<")  # another stream: plain
    out, _ = _emit(tmp_path, "stdout", same_file=True)  # systemd's default: both on the journal
    assert out.splitlines() == ["<4>gateway: a put of control/command held the caller 7.0 ms",
                                "<6>gateway: CAN socketcan/can0, wall clock",
                                "<3>controller: fatal error in a callback: boom", "<3>Traceback line",
                                "<3>driftgate: error: config x.toml: unknown field `bogus`"]


def test_a_stale_journal_stream_is_not_ours(tmp_path):
    """$JOURNAL_STREAM inherited from a parent whose stream this is not (e.g. `driftgate up` under
    systemd, its services writing to log files): no prefix."""
    f = tmp_path / "x"
    f.write_text("")
    with open(f) as fh:
        st = os.fstat(fh.fileno())
        assert log.is_journal_stream(fh, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not log.is_journal_stream(fh, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not log.is_journal_stream(fh, {"JOURNAL_STREAM": "garbage"})
        assert not log.is_journal_stream(fh, {})


def test_priorities():
    import logging

    assert [log.priority(lv) for lv in (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR,
                                        logging.CRITICAL)] == [7, 6, 4, 3, 2]


@pytest.mark.integration
def test_a_config_error_under_journald_is_one_error_line(tmp_path):
    """The CLI contract holds under systemd: one line `driftgate: error: ...` (priority 3), exit 2."""
    p = tmp_path / "bad.toml"
    p.write_text("bogus_key = 1\n")
    err_p = tmp_path / "err.txt"
    with open(err_p, "wb") as err:
        st = os.fstat(err.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        r = subprocess.run([sys.executable, "-m", "driftgate", "gateway", "--config", str(p)], stdout=err,
                           stderr=err, env=env, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in err_p.read_text().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("<3>driftgate: error: config ") and "bogus_key" in lines[0], lines
