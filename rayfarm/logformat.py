"""Log lines: one format for the whole process, chosen by ``rayfarm --log-format``.

``text`` (the default)
    ``2026-05-01 12:00:00,123 rayfarm.worker WARNING tile 1:3 of orbit-3-ab12 failed ...``
``json``
    one JSON object per line, for log collectors: ``time`` (ISO 8601, UTC, ms),
    ``level``, ``logger``, ``message``, then the process's context (:func:`set_context`:
    ``worker`` or ``scheduler``, its id), every extra field the call passed
    (``log.warning(..., extra={"job": job_id, "tile": tile_id})``) and ``exc``, the
    traceback, when there is one.

``$RAYFARM_LOG_FORMAT`` is the default when the option is not given (containers set it
once for every command). Lines go to stderr; commands log WARNING and above, the
long-running ``worker`` and ``scheduler`` also INFO (:func:`use_level`).
"""

import datetime
import json
import logging
import os
import sys

FORMATS = ("text", "json")
ENV = "RAYFARM_LOG_FORMAT"
TEXT_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"

# Attributes every LogRecord has: what is left on a record beyond them came from ``extra``.
_RECORD_ATTRS = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "taskName"}
_context = {}
_format = "text"


class JsonFormatter(logging.Formatter):
    """One JSON object per record (see the module doc)."""

    def format(self, record) -> str:
        at = datetime.datetime.fromtimestamp(record.created, tz=datetime.timezone.utc)
        out = {"time": at.isoformat(timespec="milliseconds").replace("+00:00", "Z"), "level": record.levelname,
               "logger": record.name, "message": record.getMessage()}
        out.update(_context)
        out.update({k: v for k, v in vars(record).items() if k not in _RECORD_ATTRS and not k.startswith("_")})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            out["stack"] = self.formatStack(record.stack_info)
        return json.dumps(out, default=str)


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever ``sys.stderr`` is now (not the one at setup), so a
    caller that swaps stderr (tests, a redirect) gets the lines."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


def resolve_format(option) -> str:
    """The format to use: the option, else ``$RAYFARM_LOG_FORMAT``, else text; ValueError
    naming the choices for anything else."""
    fmt = option or os.environ.get(ENV) or "text"
    if fmt not in FORMATS:
        raise ValueError(f"log format must be one of {', '.join(FORMATS)}, not {fmt!r} (from ${ENV})")
    return fmt


def configure(fmt: str = "text", level=logging.WARNING) -> None:
    """Send the root logger's records to stderr in ``fmt``, replacing what an earlier call set."""
    global _format
    _format = fmt
    root = logging.getLogger()
    for handler in [h for h in root.handlers if isinstance(h, _StderrHandler)]:
        root.removeHandler(handler)
    handler = _StderrHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    root.addHandler(handler)
    root.setLevel(level)


def current_format() -> str:
    """The format :func:`configure` set (child processes are started with it)."""
    return _format


def use_level(level) -> None:
    """Log ``level`` and above; sets up the default format first if nothing did."""
    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        configure(resolve_format(None), level)
    root.setLevel(level)


def set_context(**fields) -> None:
    """Fields every JSON line of this process carries (``worker=`` its id)."""
    _context.update({k: v for k, v in fields.items() if v is not None})


def level_of(line: str):
    """The level of one log line in either format, or None for a line that is neither."""
    line = line.strip()
    if line.startswith("{"):
        try:
            return json.loads(line).get("level")
        except (ValueError, AttributeError):
            return None
    parts = line.split(" ", 4)  # date, time, logger, level, message
    return parts[3] if len(parts) >= 4 and parts[3] in logging.getLevelNamesMapping() else None
