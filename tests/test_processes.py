"""The one worker pool of demo generation and rendering (``mpcot_rl.processes``).

A worker that dies (a simulator segfault) must not lose or duplicate work: its jobs are run
again in a fresh pool, or accounted with the record ``on_crash`` gives.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mpcot_rl.processes import run_worker_pool

_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    from pathlib import Path

    DIR = None

    def init(d):
        global DIR
        DIR = Path(d)

    def job(x):
        marker = DIR / f"seen_{x}"
        if x == 2 and not marker.exists():  # job 2 kills its worker the first time it runs
            marker.write_text("")
            os._exit(1)
        return {"x": x, "ok": True}

    if __name__ == "__main__":
        from mpcot_rl.processes import run_worker_pool

        got, queue = [], iter(range(6))
        on_crash = None
        if sys.argv[2] == "record":
            on_crash = lambda x: {"x": x, "ok": False}
        run_worker_pool(
            job, lambda in_flight: next(queue, None), got.append, workers=2,
            initializer=init, initargs=(sys.argv[1],), on_crash=on_crash,
        )
        print(json.dumps(sorted((r["x"], r["ok"]) for r in got)))
    """
)


def _run(tmp_path: Path, mode: str) -> list[list]:
    script = tmp_path / "pool.py"
    script.write_text(_SCRIPT)
    out = subprocess.run(
        [sys.executable, str(script), str(tmp_path), mode],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_jobs_lost_with_a_crashed_worker_run_again_once(tmp_path: Path) -> None:
    got = _run(tmp_path, "retry")
    xs = [x for x, _ in got]
    assert sorted(set(xs)) == list(range(6))  # nothing lost
    assert all(ok for _, ok in got)
    # a job can be in flight on the other worker when job 2's worker dies: it is lost with it
    # and run again, but never accounted twice
    assert len(xs) == len(set(xs))


@pytest.mark.slow
def test_on_crash_records_the_lost_jobs_instead(tmp_path: Path) -> None:
    got = _run(tmp_path, "record")
    assert sorted({x for x, _ in got}) == list(range(6))
    assert [2, False] in got  # the job that killed its worker is accounted as a failure


def test_bad_worker_count_is_refused() -> None:
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        run_worker_pool(print, lambda n: None, print, workers=0, initializer=print)
