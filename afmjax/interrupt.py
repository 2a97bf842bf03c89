"""Ctrl-C for long commands: exit status 130 within about a second, one line saying what was kept.

Python acts on SIGINT only between bytecodes, and a compiled JAX computation can hold the main
thread for minutes. `watch` therefore also listens on the signal's wake-up file descriptor from
a helper thread: if the main thread has not answered the interrupt after ``grace`` seconds, the
helper prints the same line and ends the process. Every file the commands keep is written
atomically (a temporary file, then a rename), so ending at any instant loses only unfinished work.
Commands say what an interruption would keep with `saving`. A Ctrl-C that lands in a callback
Python cannot raise from (a garbage-collection callback, such as JAX's) is dropped there, and
Python would print it as an "Exception ignored" traceback; inside `watch` it is dropped quietly,
and the helper thread, which saw the signal, ends the process as above.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
import time

__all__ = ["watch", "saving", "report", "write_atomic", "EXIT_INTERRUPTED"]

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C

_state = {"kept": "nothing was saved", "reported": False}
_lock = threading.Lock()


def write_atomic(path: str, data) -> None:
    """Write ``data`` (bytes, or a callable writing to the path it is given, such as a figure's
    ``savefig``) to a temporary file beside ``path``, then rename it onto ``path``: an
    interruption leaves the old file or the new one, never a part."""
    tmp = f"{path}.tmp{os.getpid()}"
    if callable(data):
        data(tmp)
    else:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)


def saving(text: str) -> None:
    """Say what an interruption from now on keeps, e.g. ``'3 of 11 figures in out/'``."""
    _state["kept"] = text


def report(prog: str = "afmjax") -> int:
    """Print the one interruption line (once) and return the exit status, 130."""
    with _lock:
        if not _state["reported"]:
            _state["reported"] = True
            sys.stderr.write(f"\n{prog}: interrupted; {_state['kept']}\n")
            sys.stderr.flush()
    return EXIT_INTERRUPTED


@contextlib.contextmanager
def watch(prog: str = "afmjax", *, grace: float = 1.5):
    """Run the body with the helper thread armed (a no-op outside the main thread)."""
    _state.update(kept="nothing was saved", reported=False)
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    r, w = socket.socketpair()
    w.setblocking(False)
    try:
        previous = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    except ValueError:  # not the main interpreter
        r.close()
        w.close()
        yield
        return

    def helper():
        while True:
            try:
                data = r.recv(64)
            except OSError:
                return
            if not data:
                return
            if signal.SIGINT in data:
                time.sleep(grace)
                report(prog)
                os._exit(EXIT_INTERRUPTED)

    hook = sys.unraisablehook

    def unraisable(unraisable_info):
        if issubclass(unraisable_info.exc_type, KeyboardInterrupt):
            return  # raising from here is impossible too; the helper ends the process after `grace`
        hook(unraisable_info)

    thread = threading.Thread(target=helper, name="afmjax-interrupt", daemon=True)
    thread.start()
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        sys.unraisablehook = hook
        signal.set_wakeup_fd(previous)
        w.close()
        r.close()
