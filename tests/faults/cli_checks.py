"""Checks the fault tests share (a module beside them: pytest puts tests/faults on sys.path)."""

from __future__ import annotations

import subprocess


def assert_exit_2(proc: subprocess.CompletedProcess, *words: str) -> str:
    """Exit 2 with one ``error: ...`` line holding every word, and no traceback; returns the line."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]
