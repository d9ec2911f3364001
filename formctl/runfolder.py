"""Run folders that formctl owns: a manifest written first, a journal of finished files, verified resume.

A run folder holds ``manifest.json`` (written before any simulation), the files it lists and
nothing else. The manifest records the command, its settings, the scenario fingerprint, the
formctl version and every file the run writes: the planned episode files (each with its size and
SHA-256 once finished) and the other outputs (``metrics.json``, ``table.json``, ...).
``manifest.journal`` gets one JSON line per finished file as soon as it is on disk, so a killed
run loses only the work in flight; opening the folder again folds the journal into the manifest.

Rules (docs/reliability.md):

- a folder with files the manifest does not list (or with no manifest at all) is refused, even
  with ``overwrite``: formctl never deletes or replaces a file it did not write;
- a manifest from another command, other settings or a changed scenario is refused unless
  ``overwrite``, which deletes exactly the files the manifest lists;
- a listed file whose size or hash does not match (or that does not load) is not counted and
  is written again;
- leftover temporary files of `formctl.io.atomic_write` next to listed files are removed;
- the folder is checked for writability by writing the manifest, before any work starts.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from formctl.errors import ConfigError
from formctl.io import strict_json

__all__ = [
    "MANIFEST",
    "JOURNAL",
    "RunFolder",
    "file_digest",
    "check_out_path",
    "fingerprint",
    "settings_diff",
]

MANIFEST = "manifest.json"
JOURNAL = "manifest.journal"
FORMAT = "formctl-run"
VERSION = 1
_TMP = re.compile(r"^\.(?P<name>.+)\.[^.]+\.tmp$")


def file_digest(path: str | Path) -> tuple[int, str]:
    """``(size in bytes, SHA-256 hex)`` of a file."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
            size += len(chunk)
    return size, h.hexdigest()


def fingerprint(obj: Any) -> str:
    """SHA-256 of the canonical JSON of ``obj`` (dataclasses via their fields)."""
    from dataclasses import asdict, is_dataclass

    def plain(o: Any) -> Any:
        if is_dataclass(o) and not isinstance(o, type):
            return plain(asdict(o))
        if isinstance(o, Mapping):
            return {str(k): plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        return o

    return hashlib.sha256(json.dumps(plain(obj), sort_keys=True, default=repr).encode()).hexdigest()


def check_out_path(out: str | Path | None, flag: str = "--out") -> Path:
    """Refuse an empty path or one that names an existing file; return it as a `Path`."""
    if out is None or str(out).strip() == "":
        raise ConfigError(f"{flag}: empty path; name an output folder")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag}: {path} is a file, not a folder")
    return path


def _plain_json(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def settings_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Human-readable ``key: old -> new`` lines for the leaves where two settings trees differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for key in sorted(set(old) | set(new), key=str):
            out += settings_diff(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    if old == new:
        return []

    def short(v: Any) -> str:
        text = json.dumps(v)
        return text if len(text) <= 40 else text[:37] + "..."

    return [f"{prefix[:-1] or 'settings'}: {short(old)} -> {short(new)}"]


class RunFolder:
    """A folder formctl owns, opened for one command with fixed settings.

    Parameters
    ----------
    path : Path
    command : str
        The subcommand (or library driver) that writes it.
    settings : dict
        Everything that makes two runs the same run (JSON-serialisable).
    scenario : str
        Scenario fingerprint (`fingerprint` of the scenario configs).
    planned : sequence of str
        Names of the files the run writes (episode files first; order kept).
    overwrite : bool
        Start over in a folder that holds another run of formctl's (deleting only its listed files).
    """

    def __init__(
        self,
        path: str | Path,
        command: str,
        settings: dict[str, Any],
        scenario: str,
        planned: Sequence[str],
        *,
        overwrite: bool = False,
        resume: bool = True,
        flag: str = "--out",
    ) -> None:
        from formctl import __version__

        self.path = check_out_path(path, flag)
        self.flag = flag
        self.command = command
        self.settings = _plain_json(settings)
        self.scenario = scenario
        self.planned = list(dict.fromkeys(planned))
        self.done: dict[str, dict[str, Any]] = {}  # verified finished files: name -> record
        self.resumed = False
        self.repaired: list[str] = []
        old = self._read_existing()
        if old is not None:
            same = old.get("command") == command and old.get("settings") == self.settings
            same = same and old.get("scenario") == scenario
            if same and resume and not overwrite:
                self.done = self._verified(old)
                self.resumed = True
            elif overwrite:
                self._clear(old)
            else:
                self._refuse_other(old)
        self.manifest: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "command": command,
            "formctl": __version__,
            "settings": self.settings,
            "scenario": scenario,
            "files": [{"file": name, **self.done.get(name, {})} for name in self.planned],
            "complete": False,
        }
        self._write_manifest()
        self._journal_reset()

    # ------------------------------------------------------------------ opening

    def _owned(self, old: Mapping[str, Any]) -> set[str]:
        return {MANIFEST, JOURNAL} | {f["file"] for f in old.get("files", []) if isinstance(f, Mapping)}

    def _read_existing(self) -> dict[str, Any] | None:
        path = self.path
        if not path.exists():
            try:
                path.mkdir(parents=True)
            except OSError as exc:
                raise ConfigError(f"{self.flag}: cannot create {path}: {exc.strerror or exc}") from None
            return None
        entries = sorted(p.name for p in path.iterdir())
        if not (path / MANIFEST).exists():
            # a run killed while writing its first manifest leaves only that write's temporary file
            leftovers = [n for n in entries if (m := _TMP.match(n)) and m.group("name") in (MANIFEST, JOURNAL)]
            for name in leftovers:
                (path / name).unlink(missing_ok=True)
            entries = [n for n in entries if n not in leftovers]
            if entries:
                raise ConfigError(
                    f"{self.flag}: {path} holds files formctl did not write ({_few(entries)}) and no {MANIFEST}; "
                    "choose an empty or new folder"
                )
            return None
        try:
            old = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
            if not isinstance(old, dict) or old.get("format") != FORMAT:
                raise ValueError("not a formctl run manifest")
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path / MANIFEST}: unreadable manifest ({exc}); remove the folder by hand") from None
        owned = self._owned(old)
        foreign = []
        for name in entries:
            m = _TMP.match(name)
            if name in owned or (m and m.group("name") in owned):
                continue
            foreign.append(name)
        if foreign:
            raise ConfigError(
                f"{self.flag}: {path} holds files its {MANIFEST} does not list ({_few(foreign)}); "
                "formctl will not touch them: move them or choose another folder"
            )
        for name in entries:  # leftovers of writes that were killed
            if _TMP.match(name):
                (path / name).unlink(missing_ok=True)
        self._fold_journal(old)
        return old

    def _fold_journal(self, old: dict[str, Any]) -> None:
        jpath = self.path / JOURNAL
        if not jpath.exists():
            return
        records = {f["file"]: f for f in old.get("files", []) if isinstance(f, Mapping)}
        for line in jpath.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line cut by a kill
            if isinstance(rec, dict) and rec.get("file") in records:
                records[rec["file"]].update(rec)
        old["files"] = list(records.values())

    def _verified(self, old: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        done: dict[str, dict[str, Any]] = {}
        for rec in old.get("files", []):
            name = rec.get("file")
            if name not in self.planned or rec.get("sha256") is None:
                continue
            why = self.check(name, rec)
            if why is None:
                done[name] = {k: v for k, v in rec.items() if k != "file"}
            else:
                self.repaired.append(f"{name} ({why})")
        return done

    def check(self, name: str, rec: Mapping[str, Any]) -> str | None:
        """Why the finished file ``name`` cannot be trusted, or None when it matches ``rec``."""
        path = self.path / name
        if not path.is_file():
            return "missing"
        size, digest = file_digest(path)
        if size != rec.get("size"):
            return f"size {size} bytes, manifest says {rec.get('size')}"
        if digest != rec.get("sha256"):
            return "contents changed (SHA-256 differs)"
        if name.endswith(".npz"):
            from formctl.io import load_episode

            try:
                load_episode(path)
            except Exception as exc:  # noqa: BLE001 - any failure to load makes it untrusted
                return f"does not load: {exc}"
        return None

    def _clear(self, old: Mapping[str, Any]) -> None:
        for name in sorted(self._owned(old) - {MANIFEST}):
            (self.path / name).unlink(missing_ok=True)

    def _refuse_other(self, old: Mapping[str, Any]) -> None:
        if old.get("command") != self.command:
            why = f"it holds a '{old.get('command')}' run, this is '{self.command}'"
        elif old.get("settings") != self.settings:
            diff = settings_diff(old.get("settings"), self.settings)
            why = "other settings (" + "; ".join(diff[:4]) + (" ..." if len(diff) > 4 else "") + ")"
        else:
            why = "the scenario changed since that run started (fingerprint differs)"
        raise ConfigError(
            f"{self.flag}: {self.path} already holds results of {why}; pass --overwrite to replace them or choose "
            "another folder"
        )

    # ------------------------------------------------------------------ writing

    def _write_manifest(self) -> None:
        from formctl.io import atomic_write_text

        try:
            atomic_write_text(self.path / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")
        except PermissionError as exc:
            raise ConfigError(f"{self.flag}: {self.path} is not writable ({exc.strerror})") from None
        except OSError as exc:
            raise ConfigError(f"{self.flag}: cannot write to {self.path}: {exc.strerror or exc}") from None

    def _journal_reset(self) -> None:
        (self.path / JOURNAL).unlink(missing_ok=True)

    def finished(self, name: str, **info: Any) -> dict[str, Any]:
        """Record that ``name`` (already written atomically) is final; ``info`` is kept with it."""
        size, digest = file_digest(self.path / name)
        rec = {"file": name, "size": size, "sha256": digest, **info}
        with open(self.path / JOURNAL, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(strict_json(rec), allow_nan=False) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.done[name] = {k: v for k, v in rec.items() if k != "file"}
        return rec

    def close(self, complete: bool = True) -> None:
        """Fold everything finished into the manifest (``complete`` when the run is whole)."""
        self.manifest["files"] = [{"file": name, **self.done.get(name, {})} for name in self.planned]
        self.manifest["complete"] = bool(complete)
        self._write_manifest()
        self._journal_reset()

    def owns(self, names: Iterable[str]) -> None:
        """Add ``names`` to the files the manifest lists (written by the caller afterwards)."""
        new = [n for n in names if n not in self.planned]
        if new:
            self.planned += new
            self.manifest["files"] += [{"file": n} for n in new]
            self._write_manifest()


def _few(names: Sequence[str], n: int = 3) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def episode_names(count: int) -> list[str]:
    """``episode_000.npz`` ... for ``count`` episodes."""
    return [f"episode_{i:03d}.npz" for i in range(count)]

