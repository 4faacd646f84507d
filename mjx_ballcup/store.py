"""The study store: measured rows in one append-only file, keyed by what was measured, so a rerun measures only what
is missing and a report is generated from the rows alone.

A store is a folder with ``store.json`` (its key fields and the settings every row shares, ``fixed``) and
``rows.jsonl`` (one JSON row a line, written and flushed a row at a time). Each row holds its key fields (for a
study: study, kind, value, seed, level, test_seed, num, ...) and what was measured. :meth:`Store.open` refuses a
store whose fixed settings differ from the ones asked for (other sizes, another config: the rows would not be
comparable), naming the first field that differs. A line cut short by a kill is dropped on reading (and said); the
rows before it are kept, and the next write cuts it off first.
"""

from __future__ import annotations

import json
import os

from mjx_ballcup import runfolder

HEADER = "store.json"
ROWS = "rows.jsonl"


class StoreError(ValueError):
    """A store that cannot be used as asked (other fixed settings, a row that contradicts a stored one)."""


def _canon(x):
    """JSON's view of a value (tuples as lists, floats as floats), so stored and fresh rows compare equal."""
    return json.loads(json.dumps(x))


def _first_difference(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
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
        head_path = os.path.join(folder, HEADER)
        head = runfolder.read_json(head_path)
        if head is None:
            os.makedirs(folder, exist_ok=True)
            runfolder.write_json(head_path, dict(key_fields=list(key_fields), fixed=fixed))
        else:
            if list(head.get("key_fields", [])) != list(key_fields):
                raise StoreError(f"{folder} is a store keyed by {head.get('key_fields')}, not {list(key_fields)}")
            held = head.get("fixed") or {}
            grown = [k for k in growable if isinstance(held.get(k), list) and isinstance(fixed.get(k), list)
                     and len(fixed[k]) > len(held[k]) and fixed[k][:len(held[k])] == held[k]]
            diff = _first_difference(held | {k: fixed[k] for k in grown}, fixed)
            if grown and not diff:
                runfolder.write_json(head_path, dict(key_fields=list(key_fields), fixed=fixed))
            if diff:
                field, had, asked = diff
                raise StoreError(f"{folder} holds rows measured with {field} = {json.dumps(had)}; this run asks for "
                                 f"{json.dumps(asked)}: name another folder, or ask for what it holds")
        return cls(folder, tuple(key_fields), fixed)

    @classmethod
    def read(cls, folder: str) -> Store:
        """An existing store, as it is (for reports)."""
        head = runfolder.read_json(os.path.join(folder, HEADER))
        if head is None:
            raise StoreError(f"{folder} holds no study store ({HEADER} is missing)")
        return cls(folder, tuple(head["key_fields"]), head["fixed"])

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
            if not line.strip():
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
                    diff = _first_difference(held[k], r)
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
