"""The study store: measured rows in one append-only file, keyed by what was measured, so a rerun measures only what
is missing and a report is generated from the rows alone.

A store is a folder's ``rows.jsonl``: its first line the header, ``{"store": {"key_fields": [...], "fixed":
{...}}}`` (what identifies a row, and the settings every row shares), then one JSON row a line, written and flushed a
row at a time. Each row holds its key fields (for a study: study, kind, value, seed, level, test_seed, num, ...) and
what was measured. :meth:`Store.open` refuses a store whose fixed settings differ from the ones asked for (other
sizes, another config: the rows would not be comparable), naming the first field that differs. A line cut short by a
kill is dropped on reading (and said); the rows before it are kept, and the next write cuts it off first. A store of
the earlier two-file layout (the header in ``store.json`` beside the rows) is read as it is, and made one file when
a run opens it to write.
"""

from __future__ import annotations

import json
import os

from mjx_ballcup import runfolder

ROWS = "rows.jsonl"
LEGACY_HEADER = "store.json"  # the earlier layout's header file


def _head_line(key_fields, fixed) -> str:
    return json.dumps(dict(store=dict(key_fields=list(key_fields), fixed=fixed))) + "\n"  # fixed in its order


def _is_head(line: str) -> bool:
    return line.startswith('{"store": ')


def head(folder: str) -> dict | None:
    """The header of the store in ``folder`` ({key_fields, fixed}), or None where it holds none."""
    path = os.path.join(folder, ROWS)
    if os.path.exists(path):
        with open(path) as f:
            first = f.readline()
        if _is_head(first):
            try:
                return json.loads(first)["store"]
            except (ValueError, KeyError):
                raise StoreError(f"{path}: its first line is not a store header") from None
    return runfolder.read_json(os.path.join(folder, LEGACY_HEADER))


def exists(folder: str) -> bool:
    """Whether ``folder`` holds a store."""
    return head(folder) is not None


def _rewrite(folder: str, key_fields, fixed) -> None:
    """The store's file with the header given and the rows it holds (one file also where it was two), replaced
    atomically (a reader never sees half a file)."""
    path, legacy = os.path.join(folder, ROWS), os.path.join(folder, LEGACY_HEADER)
    rows = ""
    if os.path.exists(path):
        with open(path) as f:
            text = f.read()
        rows = text.split("\n", 1)[1] if _is_head(text) else text
    runfolder.write_text(path, _head_line(key_fields, fixed) + rows)
    if os.path.exists(legacy):
        os.remove(legacy)


class StoreError(ValueError):
    """A store that cannot be used as asked (other fixed settings, a row that contradicts a stored one)."""


def _canon(x):
    """JSON's view of a value (tuples as lists, floats as floats), so stored and fresh rows compare equal."""
    return json.loads(json.dumps(x))


def first_difference(a, b, prefix=""):
    """(dotted field, a's, b's) of the first field in which two settings dicts differ; None where they agree."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
            if d:
                return d
        return None
    return None if a == b else (prefix.rstrip("."), a, b)


class Store:
    """Rows of one study in ``folder`` (see the module docstring); ``key_fields`` name what identifies a row."""

    def __init__(self, folder: str, key_fields: tuple[str, ...], fixed: dict):
        self.folder, self.key_fields, self.fixed = folder, tuple(key_fields), fixed
        self.path = os.path.join(folder, ROWS)
        self.dropped = 0  # lines cut short by a kill, dropped on reading

    @classmethod
    def open(cls, folder: str, key_fields, fixed: dict, growable: tuple[str, ...] = ()) -> Store:
        """The store in ``folder``, created when new; StoreError when it holds rows of other fixed settings.
        ``growable``: fixed fields holding lists that a later run may extend by appending (a study's values): the
        header then holds the longer list (the rows measured so far stay theirs)."""
        fixed = _canon(fixed)
        held_head = head(folder)
        if held_head is None:
            os.makedirs(folder, exist_ok=True)
            _rewrite(folder, key_fields, fixed)
        else:
            if list(held_head.get("key_fields", [])) != list(key_fields):
                raise StoreError(f"{folder} is a store keyed by {held_head.get('key_fields')}, not "
                                 f"{list(key_fields)}")
            held = held_head.get("fixed") or {}
            grown = [k for k in growable if isinstance(held.get(k), list) and isinstance(fixed.get(k), list)
                     and len(fixed[k]) > len(held[k]) and fixed[k][:len(held[k])] == held[k]]
            diff = first_difference(held | {k: fixed[k] for k in grown}, fixed)
            if not diff and (grown or os.path.exists(os.path.join(folder, LEGACY_HEADER))):
                _rewrite(folder, key_fields, fixed)  # the longer lists; an earlier layout's store made one file
            if diff:
                field, had, asked = diff
                raise StoreError(f"{folder} holds rows measured with {field} = {json.dumps(had)}; this run asks for "
                                 f"{json.dumps(asked)}: name another folder, or ask for what it holds")
        return cls(folder, tuple(key_fields), fixed)

    @classmethod
    def read(cls, folder: str) -> Store:
        """An existing store, as it is (for reports)."""
        held = head(folder)
        if held is None:
            raise StoreError(f"{folder} holds no study store (no {ROWS} with a store header)")
        return cls(folder, tuple(held["key_fields"]), held["fixed"])

    def key(self, row: dict) -> tuple:
        missing = [k for k in self.key_fields if k not in row]
        if missing:
            raise StoreError(f"a row lacks the key field(s) {missing}: {row}")
        return tuple(json.dumps(_canon(row[k])) for k in self.key_fields)

    def rows(self, **match) -> list[dict]:
        """Every row (in the order written), or those whose fields equal ``match``."""
        if not os.path.exists(self.path):
            return []
        out, self.dropped = [], 0
        with open(self.path) as f:
            text = f.read()
        lines = text.split("\n")
        for i, line in enumerate(lines):
            if not line.strip() or i == 0 and _is_head(line):
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines) - 1:  # the last line, cut short by a kill
                    self.dropped += 1
                    continue
                raise StoreError(f"{self.path}: line {i + 1} is not a JSON row") from None
            out.append(row)
        want = _canon(match)
        return [r for r in out if all(r.get(k) == v for k, v in want.items())]

    def keys(self) -> set:
        return {self.key(r) for r in self.rows()}

    def missing(self, wanted: list[dict], have: set | None = None) -> list[dict]:
        """The rows of ``wanted`` (dicts of key fields) that the store does not hold (``have``: its :meth:`keys`,
        read once by a caller that asks many times)."""
        have = self.keys() if have is None else have
        return [w for w in wanted if self.key(w) not in have]

    def add(self, rows: list[dict]) -> int:
        """Append ``rows`` (one flushed line each); a row already held is skipped when equal (or when it only adds
        fields the held one lacks), refused when it differs (a measurement must not change under the same key).
        Returns the number written."""
        held = {self.key(r): r for r in self.rows()}
        new = []
        for r in rows:
            r = _canon(r)
            k = self.key(r)
            if k in held:
                # a field the stored row lacks (one a later version records beside the measurement) is no change
                if held[k] != {f: x for f, x in r.items() if f in held[k]} or set(held[k]) - set(r):
                    diff = first_difference(held[k], r)
                    raise StoreError(f"{self.path} already holds {({f: r[f] for f in self.key_fields})} with "
                                     f"{diff[0]} = {diff[1]!r}, and this row says {diff[2]!r}")
                continue
            held[k] = r
            new.append(r)
        if not new:
            return 0
        if os.path.exists(self.path):  # a line cut short by a kill is cut off before writing after it
            with open(self.path, "rb+") as f:
                data = f.read()
                if data and not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
        with open(self.path, "a") as f:
            for r in new:
                f.write(json.dumps(r, sort_keys=True) + "\n")
                f.flush()
            os.fsync(f.fileno())
        return len(new)
