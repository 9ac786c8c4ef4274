"""What every entry point shares: bad input reported as one line naming what was wrong (no
traceback), exit status 2, as argparse does for its own errors."""

from __future__ import annotations

import contextlib
import sys


@contextlib.contextmanager
def one_line_errors(prog: str, *errors: type[BaseException]):
  """Inside it, an exception of one of `errors` (the kinds bad input raises: a missing file, an
  unknown dataset, a checkpoint that does not match) prints `prog: error: message` on stderr
  and exits with status 2. Anything else keeps its traceback: that is a bug to report."""
  try:
    yield
  except errors as e:
    message = e.args[0] if len(e.args) == 1 else str(e)
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2) from None
