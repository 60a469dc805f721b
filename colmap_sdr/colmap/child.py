"""pycolmap's long C++ calls and signals: extraction, matching, calibration and the refinement
(triangulation, bundle adjustment, resection) in a child process, so that Ctrl-C and SIGTERM stop
them within a second and a crash in C++ (SIGABRT on a bad file) becomes one sentence; a C++ call
made in this process keeps the signal for its end (:func:`.signals.signals_kept`).

A signal reaches Python only when the C++ call it interrupts returns: extraction or matching
would run to its end (tens of seconds to hours) after Ctrl-C. Here the parent waits for the
child, sees the signal at once and kills the child; SQLite rolls back the child's
unfinished transaction, so the database stays consistent and a rerun resumes from what it holds.

The child is a fresh interpreter started with :mod:`subprocess`, not a :mod:`multiprocessing`
process: ``fork`` in a process with pycolmap and BLAS threads can deadlock, and ``spawn``
re-imports the caller's main script, which runs a user's unguarded top-level
``colmap_sdr.reconstruct(...)`` again in the child. The call and its result travel as pickles in
a private temporary folder; a ``pycolmap.Reconstruction`` pickles as its binary model files.
The child's log records come back over a socket and are handled by the parent's loggers, so
its stage lines appear as the parent's own.

A child can be started ahead of its call (:func:`started_child`): the mapper starts the
refinement's child before the numerical stages, so that its interpreter start-up (about half a
second) overlaps them.
"""

from __future__ import annotations

import contextlib
import copyreg
import importlib
import logging
import logging.handlers
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pycolmap

from ..errors import ReconstructionError
from .disk_space import full_disk
from .scratch import current_scratch_folder, scratch_directory, scratch_folder_at

logger = logging.getLogger(__name__)

# Ctrl-C goes to the whole process group: the child ignores it from its first line on (the
# parent decides and stops it), so it never prints a KeyboardInterrupt traceback of its own.
# The child imports the colmap_sdr this process runs (an exported commit a benchmark put first
# on sys.path, say), not the one its working directory or the interpreter's path would give:
# its first argument is the folder holding this package, put first on its path.
_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent.parent)
_BOOT = (
    "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "import sys; sys.path.insert(0, sys.argv.pop(1)); "
    "from colmap_sdr.colmap.child import child_main; child_main(*sys.argv[1:])"
)


# ------------------------------------------------------------------------------------------
# reconstructions as pickles


def _reduce_reconstruction(reconstruction: pycolmap.Reconstruction) -> tuple:
    """A reconstruction as its binary model files (pycolmap's own format, exact doubles)."""
    with scratch_directory("colmap_sdr_model_") as folder:
        reconstruction.write_binary(folder)
        files = {path.name: path.read_bytes() for path in sorted(Path(folder).iterdir())}
    return _read_reconstruction, (files,)


def _read_reconstruction(files: dict[str, bytes]) -> pycolmap.Reconstruction:
    with scratch_directory("colmap_sdr_model_") as folder:
        for name, data in files.items():
            (Path(folder) / name).write_bytes(data)
        return pycolmap.Reconstruction(folder)


copyreg.pickle(pycolmap.Reconstruction, _reduce_reconstruction)


# ------------------------------------------------------------------------------------------
# the child's log records


class _RecordSender(logging.handlers.SocketHandler):
    """The standard socket handler (length-prefixed pickled records) on an open socket."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(None, None)
        self.sock = sock

    def makeSocket(self, timeout: float = 1) -> socket.socket:  # noqa: N802 - logging's name
        return self.sock


# What the child sends after a call's result is written, among its log records.
_DONE = "colmap_sdr_call_done"


def _frame(payload: dict) -> bytes:
    """The socket handler's framing: a 4-byte big-endian length, then the pickle."""
    data = pickle.dumps(payload, 1)
    return struct.pack(">L", len(data)) + data


def _read_frame(stream: Any) -> dict | None:
    """The next pickled dict the child sent, None at the end (the child exited or died)."""
    header = stream.read(4)
    if len(header) < 4:
        return None
    payload = stream.read(struct.unpack(">L", header)[0])
    return pickle.loads(payload)


def _handle(frame: dict) -> None:
    """Log the child's record with this process's loggers, as if it were logged here."""
    record = logging.makeLogRecord(frame)
    logging.getLogger(record.name).handle(record)


# ------------------------------------------------------------------------------------------
# the child's side


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this process when its parent ends (Linux's parent-death signal).

    The child ignores SIGINT and holds SIGTERM until its C++ call returns, and nothing else
    stops it when its parent is killed (SIGKILL, a benchmark's timeout): measured, an orphaned
    refinement went on with bundle adjustment at full CPU for 20 minutes. The signal follows
    the parent's thread that started the child, which outlives it (:func:`started_child`
    stops the child before its block ends). Elsewhere than on Linux nothing is done.
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1  # <linux/prctl.h>
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent ended before the signal was set: nobody waits for us


def child_main(folder: str, log_base: str, scratch: str, log_fd: str, log_level: str,
               preload: str, parent_pid: str) -> None:
    """The child's side: for each request file name read from stdin (until its end), run the
    pickled call in it, pickle its outcome (``(True, result)`` or ``(False, exception)``) next
    to it and say so on the log socket; the modules ``preload`` (comma-separated) are imported
    the first time no request waits. The child ends with its parent (``parent_pid``)."""
    _die_with_parent(int(parent_pid))
    sender = _RecordSender(socket.socket(fileno=int(log_fd)))
    root = logging.getLogger()
    root.setLevel(int(log_level))
    root.addHandler(sender)
    if log_base:
        # The parent's glog destination (colmap.output.pycolmap_log_to), which gathers every
        # process's piece into the log file when its block ends.
        glog = pycolmap.logging
        glog.logtostderr = False
        glog.alsologtostderr = False
        glog.set_log_destination(glog.INFO, log_base)
        glog.set_log_destination(glog.WARNING, "")
        glog.set_log_destination(glog.ERROR, "")
    pending = list(filter(None, preload.split(",")))
    while True:
        if pending and not select.select([sys.stdin], [], [], 0)[0]:
            # While no call waits and the parent still works: the modules of a later call would
            # load on unpickling it.
            for module in pending:
                importlib.import_module(module)
            pending = []
        if not (name := sys.stdin.readline().strip()):
            break
        request = Path(folder) / name
        with scratch_folder_at(Path(scratch) if scratch else None):
            with open(request, "rb") as file:
                function, args = pickle.load(file)
            try:
                outcome: tuple[bool, Any] = (True, function(*args))
            except Exception as exc:  # noqa: BLE001 - handed to the parent, which raises it
                outcome = (False, exc)
            try:
                payload = pickle.dumps(outcome)
            except Exception:  # noqa: BLE001 - an exception or result that does not pickle
                payload = pickle.dumps(
                    (False, RuntimeError(f"{type(outcome[1]).__name__}: {outcome[1]}")))
        request.with_suffix(".result").write_bytes(payload)
        # After the call's records on the same socket: the parent has them all when it returns.
        with sender.lock:
            sender.sock.sendall(_frame({_DONE: name}))


def _cause(returncode: int) -> str:
    if returncode < 0:
        try:
            return signal.Signals(-returncode).name
        except ValueError:
            return f"signal {-returncode}"
    return f"exit code {returncode}"


class Child:
    """A child interpreter that runs calls one at a time (:meth:`run`); see
    :func:`started_child`. A child that died (a crash in C++) is replaced at the next call."""

    def __init__(self, folder: Path, log_base: str | None, preload: tuple[str, ...]) -> None:
        self._folder = folder
        self._log_base = log_base
        self._preload = preload
        self._calls = 0
        self._process: subprocess.Popen | None = None
        self._start()

    def _start(self) -> None:
        receiver, sender = socket.socketpair()
        with contextlib.ExitStack() as stack:
            stack.callback(sender.close)  # the child holds its own copy
            # With a log capture, the child's stderr (glog's errors, a C++ stack dump) goes to
            # the log too, as a piece the capture merges: the terminal keeps one sentence.
            stderr = None if self._log_base is None else stack.enter_context(
                open(f"{self._log_base}~stderr", "ab"))
            scratch = current_scratch_folder()
            self._process = subprocess.Popen(
                [sys.executable, "-c", _BOOT, _PACKAGE_ROOT, str(self._folder),
                 self._log_base or "",
                 "" if scratch is None else str(scratch), str(sender.fileno()),
                 str(logging.getLogger("colmap_sdr").getEffectiveLevel()),
                 ",".join(self._preload), str(os.getpid())],
                stdin=subprocess.PIPE, stderr=stderr, pass_fds=(sender.fileno(),),
            )
        self._receiver = receiver
        self._records = receiver.makefile("rb")

    def run(self, function: Callable[..., Any], *args: Any, what: str) -> Any:
        """Call ``function(*args)`` in the child and return its result.

        Parameters
        ----------
        function : callable
            A module-level function (pickled by reference); its arguments and result must
            pickle.
        *args
            Its arguments.
        what : str
            What the call does, for the message if the child dies ("matching (exhaustive)").

        Returns
        -------
        The function's result; its exception is raised here.

        Raises
        ------
        ReconstructionError
            The child died without a result (a crash in C++, killed by the system); on a full
            disk the sentence says "no space left on <path>".
        KeyboardInterrupt
            Passed on once the child is stopped, as is any exception raised while waiting (the
            CLI's SIGTERM exception).
        """
        if self._process is None or self._process.poll() is not None:
            self.stop()
            self._start()
        self._calls += 1
        request = self._folder / f"request{self._calls}.pkl"
        request.write_bytes(pickle.dumps((function, args)))
        try:
            done = self._wait(request.name)
        except BaseException:
            # Ctrl-C, SIGTERM's exception: the call may not outlive the wait.
            if self._process.poll() is None:
                logger.info("stopping %s ...", what)
            self.stop(kill=True)
            raise
        result = request.with_suffix(".result")
        if not done or not result.is_file():
            returncode = self._process.wait()
            self.stop(kill=True)
            # On a full disk the log cannot say why (glog's last line is cut short): the disks
            # the child wrote to are looked at before anything frees space on them.
            log_folder = Path(self._log_base).parent if self._log_base else None
            full = full_disk([log_folder, current_scratch_folder(), self._folder])
            if full is not None:
                raise ReconstructionError(
                    f"no space left on {full}: pycolmap stopped during {what} "
                    f"({_cause(returncode)}); free some space and run the same command again"
                )
            where = "its log above" if self._log_base is None \
                else "pycolmap.log in the output folder"
            raise ReconstructionError(
                f"pycolmap stopped during {what} ({_cause(returncode)}); {where} says why"
            )
        ok, value = pickle.loads(result.read_bytes())
        result.unlink()
        request.unlink()
        if not ok:
            raise value
        return value

    def _wait(self, name: str) -> bool:
        """Send the request ``name``, handle the child's records until it says the call is
        done (True) or the child ends (False)."""
        try:
            self._process.stdin.write(f"{name}\n".encode())
            self._process.stdin.flush()
        except BrokenPipeError:
            return False  # it died starting; its exit code says how
        while (frame := _read_frame(self._records)) is not None:
            if frame.get(_DONE) == name:
                return True
            _handle(frame)
        return False

    def stop(self, *, kill: bool = False) -> None:
        """End the child: an idle one is asked to exit (so that glog writes out its buffered
        lines), one still running a call (``kill``) is killed."""
        process, self._process = self._process, None
        if process is None:
            return
        with contextlib.suppress(OSError):
            process.stdin.close()  # an idle child's end of input: it exits
        try:
            process.wait(timeout=None if not kill else 0)
        except subprocess.TimeoutExpired:
            # SIGKILL, not SIGTERM: glog's failure handler would print a stack dump for SIGTERM,
            # and SQLite survives either (its journal rolls the transaction back).
            process.kill()
            process.wait()
        except BaseException:
            process.kill()  # a signal while an idle child was still importing
            process.wait()
            raise
        # Records the child sent before it ended (an idle child's import warnings).
        with contextlib.suppress(OSError, EOFError, pickle.UnpicklingError):
            while (frame := _read_frame(self._records)) is not None:
                if _DONE not in frame:
                    _handle(frame)
        self._records.close()
        self._receiver.close()


@contextlib.contextmanager
def started_child(log_base: str | Path | None = None, *,
                  preload: tuple[str, ...] = ()) -> Iterator[Child]:
    """A child process started now, for calls later (:meth:`Child.run`); ended (killed if still
    running a call) when the block ends, also by Ctrl-C or an exception.

    Parameters
    ----------
    log_base : str or Path, optional
        glog file base of the parent's log capture; the child logs there too.
    preload : tuple of str
        Modules the child imports while it waits for the call (the call's own, so that their
        import overlaps the parent's work).
    """
    with scratch_directory("colmap_sdr_child_") as folder:
        child = None
        try:
            child = Child(Path(folder), None if log_base is None else str(log_base), preload)
            yield child
        except BaseException:
            # Also a signal that came while the child was being started: none may outlive us.
            if child is not None:
                child.stop(kill=True)
            raise
        else:
            child.stop()


def run_in_child(function: Callable[..., Any], *args: Any, what: str,
                 log_base: str | Path | None = None) -> Any:
    """Call ``function(*args)`` in a new child process and return its result
    (:meth:`Child.run`); ``log_base`` as in :func:`started_child`."""
    with started_child(log_base) as child:
        return child.run(function, *args, what=what)
