"""What the command lines share: a bad flag in one line, and user errors without a traceback.

`experiments.run`, `experiments.evaluate` and `datagen.generate` parse their flags with
`parse_flags` (an unknown ``--config.a.b`` field is one line naming it, with
ml-collections' "did you mean", instead of a traceback), catch `USER_ERRORS` around their
work and `exit_with` the message; `quiet_orbax` keeps orbax's own narration of a failure
off the terminal, where the run's one-line message says what happened.
"""

import ast
import logging
import re
import sys

from absl import app

from so3jax.workdir_lock import WorkdirLockError

# Errors whose message is the whole story: bad input, damaged or missing files, a full or
# read-only disk (so3jax.checkpoints.CheckpointError is an OSError), a held workdir.
USER_ERRORS = (ValueError, OSError, WorkdirLockError)


def _one_line(error: BaseException) -> str:
    # ml-collections nests the message in the repr of a KeyError inside an AttributeError.
    text = str(error)
    for _ in range(3):
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            break
        if not isinstance(value, str):
            break
        text = value
    return " ".join(text.split())


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, with a bad ``--config`` override reported in one line.

    Args:
      argv: the command line.

    Returns:
      The positional arguments left (what ``app.run`` passes to ``main``).
    """
    try:
        return app.parse_flags_with_usage(argv)
    except (AttributeError, KeyError, TypeError, ValueError) as error:
        text = _one_line(error)
        names = re.findall(r"'([A-Za-z_][A-Za-z0-9_]*)'", text)
        culprits = [arg for arg in argv[1:] if names and names[0] in arg]
        where = f" in {culprits[0].split('=')[0]}" if culprits else ""
        sys.exit(f"error: bad flag{where}: {text}")


def exit_with(error: BaseException) -> None:
    """Ends the program with ``error: MESSAGE`` on stderr and exit code 1.

    Args:
      error: a user error (`USER_ERRORS`).
    """
    sys.exit(f"error: {error}")


class _DropBelowCritical(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        from_orbax = "/orbax/" in record.pathname or "/tensorstore/" in record.pathname
        return not from_orbax or record.levelno >= logging.CRITICAL


def quiet_orbax() -> None:
    """Drops orbax's log records (its asynchronous threads log each failure at length)."""
    from absl import logging as absl_logging

    logging.getLogger("absl").addFilter(_DropBelowCritical())
    absl_logging.get_absl_handler().addFilter(_DropBelowCritical())
