"""Long work off Blender's main thread: a job runs a core function in a thread.

The core function gets ``progress(done, total, message)`` and ``cancelled()``; the
modal operator polls the job on a timer, shows the progress and, when it ends,
turns the result into Blender data on the main thread.
"""
from __future__ import annotations

import threading
import traceback
from typing import Any, Callable


class Job:
    def __init__(self, work: Callable[[Callable, Callable], Any]) -> None:
        self._work = work
        self._cancel = threading.Event()
        self.done, self.total, self.message = 0, 1, "starting"
        self.result: Any = None
        self.error: BaseException | None = None
        self.trace = ""
        self.thread = threading.Thread(target=self._run, name="bathywarp-job", daemon=True)

    def _progress(self, done: int, total: int, message: str) -> None:
        self.done, self.total, self.message = done, max(total, 1), message

    def _run(self) -> None:
        try:
            self.result = self._work(self._progress, self._cancel.is_set)
        except BaseException as exc:   # handed to the main thread, which reports it
            self.error = exc
            self.trace = traceback.format_exc()

    def start(self) -> "Job":
        self.thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def running(self) -> bool:
        return self.thread.is_alive()

    @property
    def fraction(self) -> float:
        return min(1.0, self.done / self.total)


#: The job of this Blender session (one at a time).
CURRENT: dict[str, Job | None] = {"job": None}
