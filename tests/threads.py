"""Running test work on several threads at once (the devices of a sharded run call so)."""

import threading


def run_at_once(work, n: int = 2) -> None:
    """Calls `work(i)` for i < n, each on its own thread, released together at a barrier.

    Joins every thread and re-raises the first exception one of them raised.
    """
    barrier = threading.Barrier(n)
    errors = []

    def body(i):
        barrier.wait()
        try:
            work(i)
        except BaseException as e:  # handed to the test's thread
            errors.append(e)

    threads = [threading.Thread(target=body, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
