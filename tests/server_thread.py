"""A stand-in server's free-running loop in a thread, for the wire tests."""

import contextlib
import threading


@contextlib.contextmanager
def running(server):
    """Run `server.run(stop)` in a thread; stop, join and close it at the end."""
    stop = threading.Event()
    thread = threading.Thread(target=server.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield server
    finally:
        stop.set()
        thread.join(5)
        server.close()
