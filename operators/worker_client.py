"""Runs the engine worker (`python -m trace_pace_addon.worker`) and follows its JSON-lines output.

A reader thread turns stdout lines into events on a queue; the caller polls from Blender's main
thread (a modal timer) or blocks (background mode). The thread never touches bpy.
"""
import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

ADDON_DIR = Path(__file__).resolve().parents[1]  # holds trace_pace_addon/ (the installed extension)
ENGINE_MODULES = ("numpy", "scipy", "shapely", "rvo2", "torch", "mujoco", "trimesh", "pxr")
_complete: set = set()  # (python, modules) known to have everything


class WorkerError(RuntimeError):
    """The worker could not start or failed; the message is meant for the status bar."""


def _missing_modules(python: str, modules=ENGINE_MODULES) -> list:
    """Modules the interpreter lacks (found without importing them; a complete one is remembered)."""
    key = (python, tuple(modules))
    if key in _complete:
        return []
    code = ("import importlib.util, json; "
            f"print(json.dumps([m for m in {list(modules)!r} if importlib.util.find_spec(m) is None]))")
    try:
        out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise WorkerError(f"Engine Python '{python}' cannot run: {e}") from None
    if out.returncode != 0 or not out.stdout.strip():
        raise WorkerError(f"Engine Python '{python}' failed: {(out.stderr.strip().splitlines() or ['no output'])[-1]}")
    missing = json.loads(out.stdout.strip().splitlines()[-1])
    if not missing:
        _complete.add(key)
    return missing


def resolve_interpreter(preference: str = "") -> str:
    """The engine's Python: the add-on preference, else $TRACE_PACE_PYTHON, else this Python if it has the deps."""
    for candidate, origin in ((preference, "the add-on preference 'Engine Python'"),
                              (os.environ.get("TRACE_PACE_PYTHON", ""), "TRACE_PACE_PYTHON")):
        if candidate:
            path = Path(bpy_abspath(candidate))
            if not path.is_file() or not os.access(path, os.X_OK):
                raise WorkerError(f"Engine Python '{candidate}' (from {origin}) is not an executable file")
            missing = _missing_modules(str(path))
            if missing:
                raise WorkerError(f"Engine Python '{candidate}' lacks {', '.join(missing)}: install the "
                                  "project's dependencies into it (pip install -e . in the project)")
            return str(path)
    if not _missing_modules(sys.executable):
        return sys.executable
    raise WorkerError("No engine Python: set Preferences > Add-ons > Trace & Pace > Engine Python to a Python "
                      f"with {', '.join(ENGINE_MODULES)} (or set TRACE_PACE_PYTHON)")


def bpy_abspath(path: str) -> str:
    """Expand `//` (blend-relative) and `~` in a user-given path."""
    bpy = sys.modules.get("bpy")  # this module also runs without Blender (the worker tests)
    if bpy is not None:
        path = bpy.path.abspath(path)
    return os.path.expanduser(path)


class WorkerJob:
    """One worker run. `poll()` gives new (fraction, message) updates; `done` / `result` / `error` tell the end."""

    def __init__(self, python: str, args: list, cwd: Path):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ADDON_DIR)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env.pop("PYTHONHOME", None)  # Blender sets it for its own Python; the engine has its own
        self._stderr = open(Path(cwd) / "worker.log", "w+")
        try:
            self.process = subprocess.Popen([python, "-u", "-m", "trace_pace_addon.worker", *map(str, args)],
                                            stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL,
                                            text=True, cwd=str(cwd), env=env)
        except OSError as e:
            self._stderr.close()
            raise WorkerError(f"Could not start the engine with '{python}': {e}") from None
        self._events = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.fraction, self.message = 0.0, "starting"
        self.eta = None  # seconds left, the engine's estimate (None until it can tell)
        self.on_progress = None  # called with (fraction, message) on every progress line
        self.result = self.error = None
        self.cancelled = False
        self.done = False

    def _read(self):
        for line in self.process.stdout:
            line = line.strip()
            if line.startswith("{"):
                try:
                    self._events.put(json.loads(line))
                except json.JSONDecodeError:
                    pass
        self._events.put(None)  # end of output

    def poll(self, timeout: float = 0.0) -> bool:
        """Take in what the worker said; True when it has finished. Blocks up to `timeout` for the first event."""
        while not self.done:
            try:
                event = self._events.get(timeout=timeout) if timeout else self._events.get_nowait()
            except queue.Empty:
                return False
            timeout = 0.0
            if event is None:
                self._finish()
            elif "progress" in event:
                self.fraction, self.message = float(event["progress"]), str(event.get("message", ""))
                self.eta = float(event["eta"]) if isinstance(event.get("eta"), (int, float)) else None
                if self.on_progress is not None:
                    self.on_progress(self.fraction, self.message)
            elif "result" in event:
                self.result = event["result"]
            elif "error" in event:
                self.error = str(event["error"])
            elif event.get("cancelled"):
                self.cancelled = True
        return True

    def _finish(self):
        code = self.process.wait()
        self._reader.join()
        if self.result is None and self.error is None and not self.cancelled:
            self._stderr.seek(0)
            tail = [ln for ln in self._stderr.read().strip().splitlines() if ln.strip()][-1:]
            self.error = f"the engine stopped (exit code {code})" + (f": {tail[0]}" if tail else "")
        self._stderr.close()
        self.done = True

    def described(self) -> str:
        """The last message with the time left: "TRACE plan 2, 2.0 s: denoising step 3/10, about 12 s left"."""
        from ..trace_pace_addon.progress import format_remaining  # here: the worker tests load this file alone
        left = format_remaining(self.eta)
        return self.message + (f", {left}" if left else "")

    def wait(self, on_progress=None) -> None:
        """Block until the worker ends, calling on_progress(fraction, message) on every progress line."""
        self.on_progress = on_progress
        while not self.poll(timeout=0.5):
            pass

    def cancel(self) -> None:
        """Stop the worker (SIGTERM; it removes its partial files) and wait for it."""
        if self.done:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.cancelled = True
        while not self.poll(timeout=1.0):
            pass
