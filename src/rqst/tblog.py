"""A run's evaluation records as TensorBoard scalars (`rqst run ... --log tensorboard`):
every number of every record of metrics.jsonl, at step `n_queries`, in event files of the
run's `tb/` directory, through tensorboardX (the optional extra `rqst[tensorboard]`),
imported only here and only when asked for.

The event files are read back (:func:`read_scalars`) when a log opens, so a resumed run
writes only the points not yet there: a replayed evaluation adds none twice, and one
whose record was written before the log (a run started without `--log`) is added."""

from __future__ import annotations

import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rqst.errors import RqstError

TB_DIR = "tb"
"""The event files' directory inside a run directory."""


class TensorBoardMissingError(RqstError, ImportError):
    """`--log tensorboard` without tensorboardX installed."""


def require_tensorboardx() -> Any:
    """The tensorboardX module.

    Raises:
        TensorBoardMissingError: it is not installed (the message says how to install it).
    """
    try:
        import tensorboardX
    except ImportError as err:
        raise TensorBoardMissingError(
            "--log tensorboard writes through tensorboardX, which is not installed: "
            "`pip install rqst[tensorboard]` (or `pip install tensorboardX`), or run without "
            "--log."
        ) from err
    return tensorboardX


def scalars_of(record: Mapping[str, Any]) -> dict[str, float]:
    """The numbers of an evaluation record, by key: everything but its step (`n_queries`)
    and its text (the method's label)."""
    return {
        k: float(v)
        for k, v in record.items()
        if k != "n_queries" and isinstance(v, int | float) and not isinstance(v, bool)
    }


class TensorBoardLog:
    """Writes evaluation records to the event files in `directory` (made if missing).

    Raises:
        TensorBoardMissingError: tensorboardX is not installed.
    """

    def __init__(self, directory: Path) -> None:
        tbx = require_tensorboardx()
        self.directory = Path(directory)
        self.logged = {
            (tag, step) for tag, points in read_scalars(directory).items() for step, _ in points
        }
        # An event file is named by the second it was opened in: a suffix counting the
        # files before it keeps a second process of the same second from overwriting one.
        n_files = len(_event_files(self.directory))
        self.writer = tbx.SummaryWriter(logdir=str(self.directory), filename_suffix=f".{n_files}")

    def write(self, record: Mapping[str, Any]) -> None:
        """Adds the record's numbers at step `n_queries`, each unless already there."""
        step = int(record["n_queries"])
        for tag, value in scalars_of(record).items():
            if (tag, step) not in self.logged:
                self.writer.add_scalar(tag, value, step)
                self.logged.add((tag, step))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def read_scalars(directory: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the event files of `directory`, by tag: (step, value) in the order
    written (files by name). A record cut off by a kill ends its file's reading.

    Raises:
        TensorBoardMissingError: tensorboardX (whose protocol buffers parse the events)
            is not installed.
    """
    files = _event_files(Path(directory))
    if not files:
        return {}
    require_tensorboardx()
    from tensorboardX.proto import event_pb2  # a TensorBoard event, as tensorboardX writes it

    out: dict[str, list[tuple[int, float]]] = {}
    for path in files:
        for data in _records(path.read_bytes()):
            event = event_pb2.Event.FromString(data)
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    out.setdefault(value.tag, []).append((int(event.step), value.simple_value))
    return out


def _event_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("events.out.tfevents.*"))


def _records(raw: bytes) -> list[bytes]:
    """The payloads of a TFRecord file: each a little-endian uint64 length, its CRC (4
    bytes), the payload, and the payload's CRC (4 bytes); a truncated tail is dropped."""
    out, at = [], 0
    while at + 12 <= len(raw):
        (length,) = struct.unpack_from("<Q", raw, at)
        end = at + 12 + length + 4
        if end > len(raw):
            break
        out.append(raw[at + 12 : at + 12 + length])
        at = end
    return out
