"""A study's checkpoint: one JSON line per finished flight, append-only, fsynced (issue 20).

``tools.study.run_jobs`` writes every flight of a study to a JSON Lines file beside the study's
outputs as soon as the flight finishes, so a study that is killed loses only the flights that
were in progress; ``wary eval ... --resume DIR`` reads the file back and flies only the rest.

The file:

* line 1, the header: ``{"checkpoint": 1, "study": S, "fn": F, "jobs": N}``; ``S`` is the
  SHA-256 of the study's job keys in job order and ``F`` the function that flies one job, so a
  checkpoint of another study (other flights, other settings, another N) is refused;
* then one line per finished flight, in the order they finished:
  ``{"i": I, "key": K, "result": R, "sha": H}``: the job's index, its key (the SHA-256 of the
  job's canonical JSON: every field of its settings, scenario, walk spec or trial seed and
  method, :func:`job_key`), the flight's result and the SHA-256 of the three, so an edited or
  forged line is refused.

Each line is written whole with one ``write`` and then flushed and fsynced.  A kill can leave
only the last line without its newline: that line is dropped (the flight is flown again) and
the file cut back to its last whole line.  Any other line that does not parse, whose checksum
or key does not match, or that repeats a flight, is refused with a one-line
:class:`~companion.errors.InputError`: the checkpoint is not what this study wrote.

Results are always taken through their JSON form (also in a run that is never interrupted), so
a resumed study's results are the same values as an uninterrupted one's.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from companion.errors import InputError

log = logging.getLogger(__name__)

VERSION = 1


def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON values, the same on every machine: a dataclass as its type name and
    the fields that make its identity (``compare``), tuples as lists, numbers exactly (a float
    by its ``repr``: every bit of it)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {
            f.name: canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.compare
        }
        return {"__type__": type(obj).__qualname__, **fields}
    if isinstance(obj, enum.Enum):
        return canonical(obj.value)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float | np.floating):
        return {"__float__": repr(float(obj))}
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return [canonical(x) for x in obj.tolist()]
    if isinstance(obj, list | tuple):
        return [canonical(x) for x in obj]
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"a study job holds a {type(obj).__name__}: no canonical form for its key")


def _sha(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def job_key(job: Any) -> str:
    """The stable key of one job: the SHA-256 of its canonical JSON (32 hex digits)."""
    return _sha(canonical(job))[:32]


def study_id(keys: Sequence[str], fn_name: str) -> str:
    """The study's identity: its job keys in job order and the function that flies them."""
    return _sha({"keys": list(keys), "fn": fn_name})[:32]


def _line_sha(index: int, key: str, result: Any) -> str:
    return hashlib.sha256(
        json.dumps([index, key, result], sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()[:32]


def _header(study: str, fn_name: str, n_jobs: int) -> dict[str, Any]:
    return {"checkpoint": VERSION, "study": study, "fn": fn_name, "jobs": n_jobs}


class Checkpoint:
    """The open checkpoint of one study: :meth:`done` (what a previous run finished, by job
    index, as JSON values) and :meth:`record` (append one finished flight)."""

    def __init__(self, path: Path, keys: Sequence[str], fn_name: str, resume: bool) -> None:
        self.path = path
        self.keys = list(keys)
        self.header = _header(study_id(self.keys, fn_name), fn_name, len(self.keys))
        self.done: dict[int, Any] = {}
        if resume:
            self.done = self._read()
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(self.header) + "\n")
        self._fh: IO[str] = path.open("a", encoding="utf-8")
        self._sync()

    def _read(self) -> dict[int, Any]:
        if not self.path.is_file():
            raise InputError(f"--resume: no checkpoint {self.path} (the study writes it there)")
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        if data and not data.endswith(b"\n"):  # the last line was being written: fly it again
            cut = len(data) - len(lines[-1])
            log.warning("%s: dropped an unfinished last line (%d bytes)", self.path, len(lines[-1]))
            with self.path.open("r+b") as fh:
                fh.truncate(cut)
        whole = lines[:-1]
        if not whole:
            raise InputError(f"--resume: {self.path} has no header line: not a study checkpoint")
        self._check_header(whole[0])
        done: dict[int, Any] = {}
        for n, raw in enumerate(whole[1:], start=2):
            index, result = self._parse(raw, n)
            if index in done:
                raise InputError(f"--resume: {self.path} line {n}: flight {index} twice")
            done[index] = result
        return done

    def _check_header(self, raw: bytes) -> None:
        try:
            got = json.loads(raw)
        except ValueError:
            got = None
        if not isinstance(got, dict) or got.get("checkpoint") != VERSION:
            raise InputError(f"--resume: {self.path} line 1 is not a wary study checkpoint header")
        if got != self.header:
            raise InputError(
                f"--resume: {self.path} was written by a different study ({got.get('jobs')} "
                f"flights of {got.get('fn')}, study {got.get('study')}; this one is "
                f"{self.header['jobs']} flights, study {self.header['study']}): same command "
                "and settings, or a fresh --out"
            )

    def _parse(self, raw: bytes, n: int) -> tuple[int, Any]:
        where = f"--resume: {self.path} line {n}"
        try:
            rec = json.loads(raw)
        except ValueError:
            raise InputError(f"{where} is not JSON: the checkpoint is damaged") from None
        if not isinstance(rec, dict) or set(rec) != {"i", "key", "result", "sha"}:
            raise InputError(f"{where} is not a flight record")
        index, key = rec["i"], rec["key"]
        if not isinstance(index, int) or not 0 <= index < len(self.keys):
            raise InputError(f"{where}: flight index {index!r} is not one of this study's")
        if key != self.keys[index] or rec["sha"] != _line_sha(index, key, rec["result"]):
            raise InputError(f"{where}: its key or checksum does not match flight {index}")
        return index, rec["result"]

    def record(self, index: int, result: Any) -> Any:
        """Append flight ``index``'s result (flushed and fsynced); its JSON form is returned."""
        text = json.dumps(result)
        plain = json.loads(text)
        key = self.keys[index]
        line = json.dumps({"i": index, "key": key, "result": plain,
                           "sha": _line_sha(index, key, plain)})  # fmt: skip
        self._fh.write(line + "\n")
        self._sync()
        return plain

    def _sync(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()
