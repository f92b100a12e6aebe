"""`every9d` killed by SIGKILL at one recording point of the driver, for tests/test_crash_resume.py:

    python tests/crash_cli.py STAGE:N[:POINT] EVERY9D-ARGS...

POINT is "before-commit" or "after-commit" (the default): right before or right after the transaction
that records the stage's N-th outcome (`every9d.pipeline.driver.commit_hook`)."""

import os
import signal
import sys


def main() -> None:
    from every9d.cli.app import main as every9d
    from every9d.pipeline import driver

    parts = sys.argv[1].split(":")
    stage, n, point = parts[0], int(parts[1]), parts[2] if len(parts) > 2 else "after-commit"

    def kill_there(s: str, k: int, p: str) -> None:
        if (s, k, p) == (stage, n, point):
            os.kill(os.getpid(), signal.SIGKILL)

    driver.commit_hook = kill_there
    every9d(sys.argv[2:])


if __name__ == "__main__":
    main()
