"""The daemon's ``save`` command: a finished result that a full disk refused is kept in memory
(``Daemon.unsaved``, one :class:`~sssi_capture.unwritten.UnwrittenResult` per name) until it is
written here (once space is freed), under another name, or discarded."""
from __future__ import annotations

import logging
from typing import Any

from .. import faults
from ..capture import ExposureOutcome
from ..output import OutputError
from ..unwritten import write_error_code
from .protocol import ProtocolError, SaveArgs

log = logging.getLogger("sssi.daemon")


def unsaved_hint(name: str, state: str, code: str = "disk_full") -> str:
    """``the result of NAME STATE: free space, then `sssi save NAME` ...`` (what to do, in words; a
    write that failed otherwise than for space: make the folder writable)."""
    fix = {"disk_full": "free space", "any": "free space or make the output folder writable"}.get(
        code, "make the output folder writable")
    return (f"the result of {name!r} {state}: {fix}, then `sssi save {name}` writes it (`--as OTHER` under "
            f"another name; `sssi save {name} --discard` drops it)")


def unsaved_name(daemon: Any, msg_id: str, args: SaveArgs) -> str:
    """The kept result ``args`` names (default: the latest kept); ``no_result``, naming those kept,
    when there is none of that name."""
    name = args.name or next(reversed(daemon.unsaved), None)
    if name is None or name not in daemon.unsaved:
        held = ", ".join(daemon.unsaved) or "none"
        raise ProtocolError("no_result", f"no unsaved result named {name!r} (unsaved: {held}); every other result "
                            "was written" if name else "nothing to save: every result was written", msg_id)
    return name


def save_unwritten(daemon: Any, msg_id: str, args: SaveArgs) -> dict[str, Any]:
    """Write (or with ``discard`` drop) one of ``daemon.unsaved`` into the daemon's output folder; a
    failed write says why and keeps it. The saved result is then the daemon's, as any other
    (``result`` returns it). The daemon runs a write on its save worker (``Daemon._start_save``)."""
    name = unsaved_name(daemon, msg_id, args)
    kept = daemon.unsaved[name]
    if args.discard:
        del daemon.unsaved[name]
        return {"name": name, "discarded": True}
    out_dir = daemon.s.output_dir
    try:
        faults.check("output_write")  # a test's slow write (SSSI_INJECT_FAULT=output_write:hang@1)
        paths = kept.write(out_dir, args.as_name, args.overwrite)
    except OutputError as e:
        raise ProtocolError("bad_name", f"{e}; the result of {name!r} is still kept: `sssi save {name} --as OTHER` "
                            f"writes it under another name, `sssi save {name} --overwrite` over one of its name",
                            msg_id) from None
    except OSError as e:
        code = write_error_code(e)
        raise ProtocolError(code, f"{kept.why_not_written(out_dir, e)}; {unsaved_hint(name, 'is still kept', code)}",
                            msg_id) from None
    del daemon.unsaved[name]
    outcome = ExposureOutcome.from_sidecar(kept.name, kept.sidecar, paths)
    daemon._keep_result(outcome)  # as an exposure's result: ``result`` answers from it
    return {"name": outcome.name, "paths": paths, "partial": outcome.partial, "stop_reason": outcome.stop_reason}


def save_at_exit(daemon: Any) -> None:
    """The daemon is stopping: each result still unsaved is written once more into its output
    folder (space may have been freed since); one that still cannot be is logged as lost. One whose
    ``save`` is still writing (past ``shutdown_grace_s``) is left to it: a second write would race it."""
    saving = getattr(daemon, "saving", None)
    worker = getattr(daemon, "worker", None)
    for name, kept in list(daemon.unsaved.items()):
        if saving and saving["name"] == name and worker is not None and worker.is_alive():
            log.error("the result of %r may be lost with the daemon: its save was still writing it when the daemon "
                      "stopped (past shutdown_grace_s, %g s); it is complete only if its sidecar %s.json is in %s",
                      name, daemon.s.shutdown_grace_s, saving["as_name"] or name, daemon.s.output_dir,
                      extra={"fields": {"name": name}})
            continue
        try:
            paths = kept.write(daemon.s.output_dir)
        except (OSError, OutputError) as e:
            why = kept.why_not_written(daemon.s.output_dir, e) if isinstance(e, OSError) else str(e)
            log.error("the result of %r was not saved and is lost with the daemon: %s", name, why,
                      extra={"fields": {"name": name}})
        else:
            log.warning("the result of %r, unsaved, was written at shutdown: %s", name,
                        paths.get("tiff") or paths.get("fits"), extra={"fields": {"name": name, "paths": paths}})
        del daemon.unsaved[name]
