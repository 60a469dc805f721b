"""pycolmap's long C++ calls and signals: extraction and matching in a child process, so that
Ctrl-C and SIGTERM stop them within a second and a crash in C++ (SIGABRT on a bad file) becomes
one sentence; bundle adjustment in this process with the signal kept (:func:`signals_kept`).

A signal reaches Python only when the C++ call it interrupts returns: extraction or matching
would run to its end (tens of seconds to hours) after Ctrl-C. Here the parent waits for the
child, sees the signal at once and kills the child; SQLite rolls back the child's
unfinished transaction, so the database stays consistent and a rerun resumes from what it holds.

The child is a fresh interpreter started with :mod:`subprocess`, not a :mod:`multiprocessing`
process: ``fork`` in a process with pycolmap and BLAS threads can deadlock, and ``spawn``
re-imports the caller's main script, which runs a user's unguarded top-level
``colmap_sdr.reconstruct(...)`` again in the child. The call and its result travel as pickles in
a private temporary folder.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ..errors import ReconstructionError
from .database import scratch_directory

logger = logging.getLogger(__name__)

# Ctrl-C goes to the whole process group: the child ignores it from its first line on (the
# parent decides and stops it), so it never prints a KeyboardInterrupt traceback of its own.
_BOOT = (
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "import sys; from colmap_sdr.colmap.child import child_main; child_main(*sys.argv[1:])"
)


def child_main(request_path: str, result_path: str) -> None:
    """The child's side: run the pickled call in ``request_path``, pickle its outcome
    (``(True, result)`` or ``(False, exception)``) to ``result_path``."""
    with open(request_path, "rb") as file:
        function, args, log_base = pickle.load(file)
    if log_base is not None:
        import pycolmap

        # The parent's glog destination (colmap.output.pycolmap_log_to), which gathers every
        # process's piece into the log file when its block ends.
        glog = pycolmap.logging
        glog.logtostderr = False
        glog.alsologtostderr = False
        glog.set_log_destination(glog.INFO, log_base)
        glog.set_log_destination(glog.WARNING, "")
        glog.set_log_destination(glog.ERROR, "")
    try:
        outcome: tuple[bool, Any] = (True, function(*args))
    except Exception as exc:  # noqa: BLE001 - handed to the parent, which raises it
        outcome = (False, exc)
    try:
        payload = pickle.dumps(outcome)
    except Exception:  # noqa: BLE001 - an exception or result that does not pickle
        payload = pickle.dumps((False, RuntimeError(f"{type(outcome[1]).__name__}: {outcome[1]}")))
    Path(result_path).write_bytes(payload)


@contextlib.contextmanager
def signals_kept() -> Iterator[None]:
    """Deliver a Ctrl-C or SIGTERM that arrives during the block once it ends, even if a
    pycolmap call in it swallowed the exception.

    A signal that arrives while pycolmap's bundle adjustment runs is handled when the solve
    returns (measured on dino: a 46 s round ran to its end), and the exception raised then did
    not always come out of the call: the caller went on to the next round, Ctrl-C was lost. Here
    the signal is recorded, and the handler installed before is called with it as the block
    ends (a ``KeyboardInterrupt``, the CLI's SIGTERM exception). Outside the main thread
    signals cannot be handled and the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    # An ignored signal stays ignored (SIGINT in a background job of a script).
    previous = {s: h for s in (signal.SIGINT, signal.SIGTERM)
                if (h := signal.getsignal(s)) != signal.SIG_IGN}

    def record(signum: int, frame: object) -> None:
        received.append(signum)
        raise KeyboardInterrupt  # what stops pycolmap's solver at its next check

    for signum in previous:
        signal.signal(signum, record)
    try:
        yield
    except KeyboardInterrupt:
        if not received:
            raise
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if received:
        _deliver(received[0], previous[received[0]])


def _deliver(signum: int, handler: Any) -> None:
    """Act on ``signum`` as ``handler`` (what ``signal.getsignal`` returned) would have."""
    if callable(handler):
        handler(signum, None)
    elif handler == signal.SIG_DFL:
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def _cause(returncode: int) -> str:
    if returncode < 0:
        try:
            return signal.Signals(-returncode).name
        except ValueError:
            return f"signal {-returncode}"
    return f"exit code {returncode}"


def run_in_child(function: Callable[..., Any], *args: Any, what: str,
                 log_base: str | Path | None = None) -> Any:
    """Call ``function(*args)`` in a child process and return its result.

    Parameters
    ----------
    function : callable
        A module-level function (pickled by reference); its arguments and result must pickle.
    *args
        Its arguments.
    what : str
        What the call does, for the message if the child dies ("matching (exhaustive)").
    log_base : str or Path, optional
        glog file base of the parent's log capture; the child logs there too.

    Returns
    -------
    The function's result; its exception is raised here.

    Raises
    ------
    ReconstructionError
        The child died without a result (a crash in C++, killed by the system).
    KeyboardInterrupt
        Passed on once the child is stopped, as is any exception raised while waiting (the
        CLI's SIGTERM exception).
    """
    with scratch_directory("colmap_sdr_child_") as folder:
        request, result = Path(folder) / "request.pkl", Path(folder) / "result.pkl"
        request.write_bytes(pickle.dumps((function, args, None if log_base is None else str(log_base))))
        child = None
        try:
            with contextlib.ExitStack() as stack:
                # With a log capture, the child's stderr (glog's errors, a C++ stack dump) goes
                # to the log too, as a piece the capture merges: the terminal keeps one sentence.
                stderr = None if log_base is None else stack.enter_context(
                    open(f"{log_base}~stderr", "ab"))
                child = subprocess.Popen([sys.executable, "-c", _BOOT, str(request), str(result)],
                                         stdin=subprocess.DEVNULL, stderr=stderr)
            returncode = child.wait()
        except BaseException:
            # Also a signal that came while the child was being started: none may outlive us.
            if child is not None:
                logger.info("stopping %s ...", what)
                # SIGKILL, not SIGTERM: glog's failure handler would print a stack dump for
                # SIGTERM, and SQLite survives either (its journal rolls the transaction back).
                child.kill()
                child.wait()
            raise
        if returncode != 0 or not result.is_file():
            where = "its log above" if log_base is None else "pycolmap.log in the output folder"
            raise ReconstructionError(
                f"pycolmap stopped during {what} ({_cause(returncode)}); {where} says why"
            )
        ok, value = pickle.loads(result.read_bytes())
    if not ok:
        raise value
    return value
