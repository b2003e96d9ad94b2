"""Long work off Blender's main thread: a job runs a core function in a thread.

The core function gets ``progress(done, total, message)`` and ``cancelled()``.
:class:`JobOperator` is the operator side, shared by every long operator (the
correction, the orientation): in the UI a modal timer polls the job, shows its
progress in the panel, the status bar and the window's progress, and Esc (or the
panel's *Cancel*, ``bathywarp.cancel_correction``) asks it to stop; in background
mode (scripts) ``execute`` waits for the job, and Ctrl-C asks it to stop. When the
job ends its result becomes Blender data on the main thread, under the guard of
:mod:`.safety`.
"""
from __future__ import annotations

import sys
import threading
import traceback
from typing import Any, Callable

import bpy

from ..core.errors import BathywarpError, Cancelled
from .safety import guarded, run_guarded


class Job:
    """``work(progress, cancelled)`` in a daemon thread; ``kind`` names it to the user (a correction, an
    orientation), ``cancel_text`` is the status (the setting ``status_prop``) once it is asked to stop."""

    def __init__(self, work: Callable[[Callable, Callable], Any], kind: str = "correction",
                 cancel_text: str = "cancelling...", status_prop: str = "status") -> None:
        self._work = work
        self.kind, self.cancel_text, self.status_prop = kind, cancel_text, status_prop
        self._cancel = threading.Event()
        self.done, self.total, self.message = 0, 1, "starting"
        self.result: Any = None
        self.error: BaseException | None = None
        self.trace = ""
        self.thread = threading.Thread(target=self._run, name=f"bathywarp-{kind}", daemon=True)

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
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    @property
    def running(self) -> bool:
        return self.thread.is_alive()

    @property
    def fraction(self) -> float:
        return min(1.0, self.done / self.total)


#: The job of this Blender session (one at a time).
CURRENT: dict[str, Job | None] = {"job": None}


def busy() -> Job | None:
    job = CURRENT["job"]
    return job if job is not None and job.running else None


def wait_for(job: Job) -> Any:
    """Run ``job`` on this thread's behalf and wait (background mode); a first Ctrl-C cancels it as Esc does,
    a second one leaves at once. Returns its result or raises its error."""
    CURRENT["job"] = job.start()
    shown = None
    while job.running:
        try:
            job.thread.join(0.1)
        except KeyboardInterrupt:
            if job.cancel_requested:
                raise
            job.cancel()
            print(f"Bathywarp: {job.cancel_text} (interrupt again to leave at once)", file=sys.stderr)
        if job.message != shown:
            shown = job.message
            print(f"Bathywarp {job.kind}: {shown}", file=sys.stderr)
    if job.error is not None:
        raise job.error
    return job.result


class JobOperator:
    """The operator side of a job. A subclass gives:

    - ``job_kind`` (named in messages), ``status_prop`` (the setting showing its status),
      ``cancel_text`` and ``cancelled_text`` (the status once asked to stop, and once stopped);
    - ``_prepare(context) -> (work, payload)``: checks and reads everything on the main
      thread (errors raise and are reported before any work), ``work(progress, cancelled)``
      is what runs in the thread;
    - ``_finish(context, result, payload) -> {"FINISHED"}``: the result into Blender data.
    """

    job_kind = "correction"
    status_prop = "status"
    cancel_text = "cancelling..."
    cancelled_text = "cancelled"
    _timer = None

    def _job(self, work) -> Job:
        running = busy()
        if running is not None:
            raise BathywarpError(f"a{'n' if running.kind[0] in 'aeiou' else ''} {running.kind} is already running: "
                                 "wait for it or cancel it")
        return Job(work, self.job_kind, self.cancel_text, self.status_prop)

    def _status(self, context, text: str) -> None:
        setattr(context.scene.bathywarp, self.status_prop, text)

    @guarded
    def execute(self, context):
        """Blocking run: for scripts and background mode."""
        work, payload = self._prepare(context)
        job = self._job(work)
        try:
            result = wait_for(job)
        except Cancelled as exc:
            self.report({"WARNING"}, str(exc))
            self._status(context, self.cancelled_text)
            return {"CANCELLED"}
        return self._finish(context, result, payload)

    @guarded
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        return self._start_modal(context)

    def _start_modal(self, context):
        work, payload = self._prepare(context)
        job = self._job(work)
        self._payload = payload
        CURRENT["job"] = job.start()
        s = context.scene.bathywarp
        s.running, s.progress, s.job_kind = True, 0.0, self.job_kind
        self._status(context, "starting")
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = CURRENT["job"]
        s = context.scene.bathywarp
        if event.type == "ESC" and job is not None and job.running:
            job.cancel()
            self._status(context, job.cancel_text)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        s.progress = 100.0 * job.fraction
        if not job.cancel_requested:
            self._status(context, job.message)
        context.window_manager.progress_update(s.progress)
        context.workspace.status_text_set(f"Bathywarp: {job.message} ({s.progress:.0f}%)  Esc: cancel")
        for area in context.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
        if job.running:
            return {"PASS_THROUGH"}
        self._end(context)
        return run_guarded(self, context, lambda: self._complete(context, job))

    def _complete(self, context, job: Job):
        if isinstance(job.error, Cancelled):
            self.report({"WARNING"}, str(job.error))
            self._status(context, self.cancelled_text)
            return {"CANCELLED"}
        if job.error is not None:
            self._status(context, "failed")
            raise job.error
        return self._finish(context, job.result, self._payload)

    def _end(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        context.workspace.status_text_set(None)
        context.scene.bathywarp.running = False
