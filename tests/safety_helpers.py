"""Shared helpers of the ``tests/test_safety_*.py`` files (issue 8: nothing lost, nothing silently
wrong): a tiny simulated dataset, in-process CLI runs, and subprocess runs that receive signals."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocorecon.cli.main import main
from mocorecon.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]

#: A ``mocorecon`` entry point for subprocesses that pause after writing the NIfTI
#: (``nibabel.save``) or the motion plot (``Figure.savefig``), so that a signal arrives while the
#: outputs are being written. The patch is made at import, so the spawned batch workers, which
#: import the parent's main module, get it too. With ``MOCO_TEST_MARK`` set, each pausing process
#: writes a file named by its pid into that folder; ``MOCO_TEST_PAUSE`` is ``nifti`` or ``plot``.
WRAPPER = '''
import os
import sys
import time
from pathlib import Path

import nibabel
from matplotlib.figure import Figure


def _pausing(save, what):
    def slow(*args, **kwargs):
        out = save(*args, **kwargs)
        mark = os.environ.get("MOCO_TEST_MARK")
        if mark and os.environ.get("MOCO_TEST_PAUSE", "nifti") == what:
            Path(mark, str(os.getpid())).write_text(what)
            time.sleep(float(os.environ.get("MOCO_TEST_SLEEP", "120")))
        return out
    return slow


nibabel.save = _pausing(nibabel.save, "nifti")
Figure.savefig = _pausing(Figure.savefig, "plot")

if __name__ == "__main__":
    from mocorecon.cli.main import main

    sys.exit(main(sys.argv[1:]))
'''


_DATASET: list[Path] = []


def make_dataset(factory: pytest.TempPathFactory) -> Path:
    """A 16x16x8, 2-coil moving phantom with its csv log, cross-calibration and configs, made once
    per test session (tests that modify files work on a copy)."""
    if not _DATASET or not (_DATASET[0] / "recon.yaml").exists():
        out = factory.mktemp("safety_data")
        simulate(out, matrix=(16, 16, 8), n_coils=2, seed=3)
        _DATASET[:] = [out]
    return _DATASET[0]


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run the CLI expecting a failure: one line on stderr, no traceback."""
    rc, _, err = run_cli(argv, capsys)
    assert "Traceback" not in err, err
    lines = [line for line in err.strip().splitlines() if not line.startswith(("WARNING", "  "))]
    assert len(lines) == 1, err
    return rc, lines[0]


def hidden_files(folder: Path) -> list[str]:
    """Temporary files the atomic writers use are hidden (``.name.random.tmp.ext``)."""
    return sorted(p.name for p in Path(folder).rglob(".*"))


def write_wrapper(folder: Path) -> Path:
    path = folder / "mocorecon_slow_save.py"
    path.write_text(WRAPPER)
    return path


def subprocess_env(mark: Path | None = None, sleep_s: float = 120.0, pause: str = "nifti") -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    if mark is not None:
        env["MOCO_TEST_MARK"] = str(mark)
        env["MOCO_TEST_SLEEP"] = str(sleep_s)
        env["MOCO_TEST_PAUSE"] = pause
    return env


def start(argv: list[str], wrapper: Path, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(wrapper), *map(str, argv)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=str(wrapper.parent))


def wait_for_marks(mark: Path, n: int, proc: subprocess.Popen[str], timeout_s: float = 120.0) -> list[int]:
    """Pids of the processes that reached the pause (at least ``n``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pids = [int(p.name) for p in mark.iterdir()]
        if len(pids) >= n:
            return pids
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"exited early with {proc.returncode}:\n{out}\n{err}")
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"only {len(list(mark.iterdir()))} of {n} processes reached the pause")


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, which nothing reaps in some containers, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return state not in ("Z", "X")


def wait_dead(pids: list[int], timeout_s: float = 20.0) -> list[int]:
    """The pids still alive after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.1)
    return [p for p in pids if alive(p)]
