"""Run the real `ugrt` entry point in-process, through its own error handler (tests only)."""

from __future__ import annotations

import sys


def run_ugrt(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """`ugrt ARGS`: (exit code, stdout, stderr)."""
    from ugrt.localize.cli import main

    monkeypatch.setattr(sys, "argv", ["ugrt", *map(str, args)])
    code = 0
    try:
        main()
    except SystemExit as e:
        code = e.code or 0
    out = capsys.readouterr()
    return code, out.out, out.err
