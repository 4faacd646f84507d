"""The study store: rows keyed by what was measured; what is missing; other sizes refused; a kill mid-line."""

import json

import pytest

from mjx_ballcup.store import Store, StoreError

KEY = ("study", "value", "seed", "level")


def row(value, seed, level, rate):
    return dict(study="s", value=value, seed=seed, level=level, success_rate=rate)


def test_rows_are_kept_and_only_the_missing_ones_reported(tmp_path):
    st = Store.open(str(tmp_path), KEY, dict(num=100, test_seed=7))
    assert st.add([row(0, 0, 1.0, 0.9), row(0, 1, 1.0, 0.8)]) == 2
    assert st.add([row(0, 0, 1.0, 0.9)]) == 0  # the same measurement again: nothing written
    want = [dict(study="s", value=0, seed=s, level=lvl) for s in (0, 1) for lvl in (1.0, 2.0)]
    assert st.missing(want) == [dict(study="s", value=0, seed=0, level=2.0),
                                dict(study="s", value=0, seed=1, level=2.0)]
    again = Store.open(str(tmp_path), KEY, dict(num=100, test_seed=7))  # reopened: the rows are on disk
    assert [r["success_rate"] for r in again.rows(seed=1)] == [0.8]


def test_other_sizes_are_refused_naming_the_field(tmp_path):
    Store.open(str(tmp_path), KEY, dict(num=100, base=dict(phase_b=dict(iterations=20))))
    with pytest.raises(StoreError, match=r"base.phase_b.iterations = 20; this run asks for 30"):
        Store.open(str(tmp_path), KEY, dict(num=100, base=dict(phase_b=dict(iterations=30))))
    with pytest.raises(StoreError, match="keyed by"):
        Store.open(str(tmp_path), ("study",), dict(num=100, base=dict(phase_b=dict(iterations=20))))


def test_a_growable_list_may_only_be_extended_by_appending(tmp_path):
    a, b = dict(index=0, label="a"), dict(index=1, label="b")
    st = Store.open(str(tmp_path), KEY, dict(num=100, values=[a]), growable=("values",))
    st.add([row(0, 0, 1.0, 0.9)])
    for other in ([b], [b, a], [dict(a, label="x"), b]):  # replaced, reordered, changed: refused
        with pytest.raises(StoreError, match="values"):
            Store.open(str(tmp_path), KEY, dict(num=100, values=other), growable=("values",))
    with pytest.raises(StoreError, match="values"):  # not growable here
        Store.open(str(tmp_path), KEY, dict(num=100, values=[a, b]))
    with pytest.raises(StoreError, match="num"):  # a longer list does not excuse another difference
        Store.open(str(tmp_path), KEY, dict(num=200, values=[a, b]), growable=("values",))
    grown = Store.open(str(tmp_path), KEY, dict(num=100, values=[a, b]), growable=("values",))
    assert [r["success_rate"] for r in grown.rows()] == [0.9]  # the rows measured so far stay
    assert Store.read(str(tmp_path)).fixed["values"] == [a, b]
    with pytest.raises(StoreError, match="values"):  # and the held list cannot shrink back
        Store.open(str(tmp_path), KEY, dict(num=100, values=[a]), growable=("values",))


def test_a_measurement_does_not_change_under_its_key(tmp_path):
    st = Store.open(str(tmp_path), KEY, {})
    st.add([row(0, 0, 1.0, 0.9)])
    with pytest.raises(StoreError, match="success_rate = 0.9"):
        st.add([row(0, 0, 1.0, 0.7)])
    with pytest.raises(StoreError, match="lacks the key field"):
        st.add([dict(study="s", value=0)])


def test_a_line_cut_short_by_a_kill_is_dropped_then_cut_off(tmp_path):
    st = Store.open(str(tmp_path), KEY, {})
    st.add([row(0, 0, 1.0, 0.9), row(0, 1, 1.0, 0.8)])
    with open(st.path, "a") as f:
        f.write(json.dumps(row(0, 2, 1.0, 0.7))[:25])  # killed while writing the third row
    assert len(st.rows()) == 2 and st.dropped == 1
    assert st.missing([dict(study="s", value=0, seed=2, level=1.0)])  # measured again on the rerun
    st.add([row(0, 2, 1.0, 0.7)])
    assert [r["seed"] for r in st.rows()] == [0, 1, 2] and st.dropped == 0
    lines = open(st.path).read().splitlines()
    assert len(lines) == 4 and all(json.loads(x) for x in lines)  # the header and the three rows


def test_a_store_that_is_not_one(tmp_path):
    with pytest.raises(StoreError, match="no study store"):
        Store.read(str(tmp_path))
    st = Store.open(str(tmp_path), KEY, {})
    with open(st.path, "w") as f:
        f.write("not json\n" + json.dumps(row(0, 0, 1.0, 0.9)) + "\n")
    with pytest.raises(StoreError, match="line 1 is not a JSON row"):
        st.rows()


def test_a_store_is_one_file_and_an_earlier_two_file_store_is_read_then_made_one(tmp_path):
    new = Store.open(str(tmp_path / "new"), KEY, dict(num=100))
    new.add([row(0, 0, 1.0, 0.9)])
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["rows.jsonl"]
    first = json.loads(open(new.path).readline())
    assert first == {"store": {"key_fields": list(KEY), "fixed": {"num": 100}}}
    assert [r["seed"] for r in Store.read(str(tmp_path / "new")).rows()] == [0]  # the header is not a row
    # the earlier layout: the header in store.json beside the rows
    old = tmp_path / "old"
    old.mkdir()
    (old / "store.json").write_text(json.dumps(dict(key_fields=list(KEY), fixed=dict(num=100))))
    (old / "rows.jsonl").write_text(json.dumps(row(0, 0, 1.0, 0.9)) + "\n" + json.dumps(row(0, 1, 1.0, 0.8)) + "\n")
    read = Store.read(str(old))  # a report reads it as it is, writing nothing
    assert read.fixed == {"num": 100} and len(read.rows()) == 2 and (old / "store.json").exists()
    with pytest.raises(StoreError, match="num = 100"):  # other sizes: refused, the folder left as it was
        Store.open(str(old), KEY, dict(num=200))
    assert (old / "store.json").exists()
    opened = Store.open(str(old), KEY, dict(num=100))  # a run opens it to write: one file, the same rows
    assert sorted(p.name for p in old.iterdir()) == ["rows.jsonl"]
    assert [r["success_rate"] for r in opened.rows()] == [0.9, 0.8]
    assert opened.add([row(0, 1, 1.0, 0.8), row(0, 2, 1.0, 0.7)]) == 1
    assert [r["seed"] for r in Store.read(str(old)).rows()] == [0, 1, 2]
