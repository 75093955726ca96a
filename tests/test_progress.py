"""Progress bars: live on a terminal, silent in logs and CI, and verbose / callback unchanged."""

from __future__ import annotations

import fcntl
import io
import os
import pty
import struct
import subprocess
import sys
import termios
import textwrap
from pathlib import Path

import numpy as np
import pytest

import jaxspectral as js
from jaxspectral._cli import build_parser
from jaxspectral._progress import progress_bar, progress_enabled


class _Terminal(io.StringIO):
    """A text stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def _problem():
    mesh = js.shapes.ellipsoid(1)
    target = np.asarray(js.spectrum(js.shapes.icosphere(1), 6)[0])
    return mesh, target


def test_progress_enabled_rules():
    assert progress_enabled(True, io.StringIO()) is True
    assert progress_enabled(False, _Terminal()) is False
    assert progress_enabled(None, _Terminal()) is False
    assert progress_enabled("auto", _Terminal()) is True
    assert progress_enabled("auto", io.StringIO()) is False  # a log file, a pipe, CI
    with pytest.raises(ValueError, match="progress must be"):
        progress_enabled("yes", io.StringIO())


def test_disabled_bar_writes_nothing():
    stream = io.StringIO()
    with progress_bar(5, "auto", desc="x", stream=stream) as bar:
        for _ in range(5):
            bar.set_postfix_str("loss=1", refresh=False)
            bar.update()
    assert stream.getvalue() == ""


def test_isospectralize_bar_on_a_terminal(monkeypatch, capsys):
    """``progress="auto"`` with stderr a terminal: a bar with loss, eigenvalue error and step time; ``verbose``
    lines and ``callback`` calls as without it."""
    mesh, target = _problem()
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    seen = []
    res = js.isospectralize(mesh, target, k=5, steps=12, verbose=4, callback=lambda i, rec: seen.append(i),
                            tol=0.0)
    out = term.getvalue()
    assert "isospectralize" in out and "12/12" in out
    assert "loss=" in out and "eig_error=" in out and "ms/step" in out
    assert seen == list(range(12)) and res.history.loss.shape == (12,)
    printed = capsys.readouterr().out
    assert printed.count("step ") == 4  # steps 0, 4, 8 and the last, above the bar


@pytest.mark.slow  # the log (non-terminal) output is checked by test_100_step_isospectralize_in_a_terminal_and_in_a_log
def test_no_bar_when_not_a_terminal(monkeypatch, capsys):
    mesh, target = _problem()
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    js.isospectralize(mesh, target, k=5, steps=3, tol=0.0)
    assert sys.stderr.getvalue() == ""
    js.isospectralize(mesh, target, k=5, steps=3, tol=0.0, progress=True)
    assert "3/3" in sys.stderr.getvalue()
    sys.stderr.seek(0)
    sys.stderr.truncate()
    js.isospectralize(mesh, target, k=5, steps=3, tol=0.0, progress=False)
    assert sys.stderr.getvalue() == "" and capsys.readouterr().out == ""


_SCRIPT = textwrap.dedent("""
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jaxspectral as js
    mesh = js.shapes.ellipsoid(1)
    target = np.asarray(js.spectrum(js.shapes.icosphere(1), 6)[0])
    res = js.isospectralize(mesh, target, k=5, steps=100, tol=0.0)  # stderr: the terminal
    print("done", res.history.loss.shape[0], flush=True)
    with open(sys.argv[1], "w") as log:  # then stderr captured in a file, as in CI logs
        sys.stderr = log
        res = js.isospectralize(mesh, target, k=5, steps=100, tol=0.0)
        sys.stderr = sys.__stderr__
    print("logged", res.history.loss.shape[0])
""")


def _run(log: Path) -> tuple[str, str]:
    """Run :data:`_SCRIPT` with stderr a real pseudo-terminal (120 columns); returns its stdout and what the
    terminal showed. The second run writes its stderr to ``log``. One process for both (one start and import of
    JAX); XLA without LLVM optimisation, since the tiny problem's cost is compilation."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": " ".join(filter(None, (os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0")))}
    env.pop("TQDM_DISABLE", None)
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a 120-column terminal
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT, str(log)], stdout=subprocess.PIPE, stderr=follower,
                            env=env)
    os.close(follower)
    chunks = []
    while True:
        try:
            data = os.read(leader, 65536)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    out = proc.communicate(timeout=300)[0].decode()
    os.close(leader)
    assert proc.returncode == 0, b"".join(chunks).decode(errors="replace")
    return out, b"".join(chunks).decode(errors="replace")


def test_100_step_isospectralize_in_a_terminal_and_in_a_log(tmp_path):
    """A real pseudo-terminal gets a live bar, redrawn in place (carriage returns) up to 100/100; the same run
    with stderr captured in a file, as in CI logs, prints no bar at all."""
    out, err = _run(tmp_path / "stderr.log")
    assert "done 100" in out and "logged 100" in out
    assert "100/100" in err and "eig_error=" in err
    assert err.count("\r") >= 3, err
    log = (tmp_path / "stderr.log").read_text()
    assert "it/s" not in log and "step/s" not in log and "s/step]" not in log and "100/100" not in log, log
    assert "isospectralize" not in log and "eig_error=" not in log, log


def test_cli_demo_progress_option():
    args = build_parser().parse_args(["demo", "--quick", "--progress", "never"])
    assert args.progress == "never"
    assert build_parser().parse_args(["demo"]).progress == "auto"
