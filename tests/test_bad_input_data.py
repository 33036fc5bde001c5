"""Bad datasets and manifests (``federated.data.load_experiment``): a DataError naming the file and
the key or line, never another exception, and the data folder left as it was.

The data are one real smoke run (``sim.datasets.generate``), copied and tampered with per case.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from badinput import snapshot
from federated.data import DataError, load_experiment

CSV = "a1__cruise.csv"


@pytest.fixture
def smoke_folder(smoke_data) -> Path:
    """The smoke experiment's data folder (the session's, never written: tests copy it)."""
    return smoke_data / "smoke" / "data"


def manifest(edit):
    """Tamper with manifest.json: ``edit(dict)`` may change it in place or return a replacement."""
    def mutate(folder: Path) -> None:
        path = folder / "manifest.json"
        data = json.loads(path.read_text())
        out = edit(data)
        path.write_text(json.dumps(data if out is None else out))
    return mutate


def raw(name: str, content: bytes | None):
    """Replace a file's bytes (None: delete it)."""
    def mutate(folder: Path) -> None:
        (folder / name).unlink()
        if content is not None:
            (folder / name).write_bytes(content)
    return mutate


def csv_lines(edit):
    """Edit the lines of the a1/cruise dataset: ``edit(list of lines)`` in place."""
    def mutate(folder: Path) -> None:
        path = folder / CSV
        lines = path.read_text().splitlines()
        edit(lines)
        path.write_text("\n".join(lines) + "\n")
    return mutate


def setitem(lines, i, value):
    lines[i] = value


def to_folder(name: str):
    def mutate(folder: Path) -> None:
        (folder / name).unlink()
        (folder / name).mkdir()
    return mutate


# (id, mutate(data folder), substrings of the DataError besides the file name, file name)
CASES = [
    ("manifest_a_number", raw("manifest.json", b"3\n"), ["JSON object", "int"], "manifest.json"),
    ("manifest_a_list", raw("manifest.json", b"[]\n"), ["JSON object", "list"], "manifest.json"),
    ("manifest_a_string", raw("manifest.json", b'"data"\n'), ["JSON object"], "manifest.json"),
    ("manifest_not_json", raw("manifest.json", b"{\n"), ["not valid JSON"], "manifest.json"),
    ("manifest_not_utf8", raw("manifest.json", b'{"experiment": "caf\xe9"}\n'), ["line 1", "UTF-8"], "manifest.json"),
    ("manifest_missing", raw("manifest.json", None), ["manifest missing"], "manifest.json"),
    ("manifest_a_folder", to_folder("manifest.json"), ["is a folder"], "manifest.json"),
    ("key_missing", manifest(lambda m: m.pop("step_length") and None), ["step_length", "missing"], "manifest.json"),
    ("step_length_string", manifest(lambda m: m.update(step_length="abc")), ["step_length", "'abc'"], "manifest.json"),
    ("step_length_negative", manifest(lambda m: m.update(step_length=-0.1)), ["step_length", "> 0"], "manifest.json"),
    ("step_length_bool", manifest(lambda m: m.update(step_length=True)), ["step_length"], "manifest.json"),
    ("step_length_null", manifest(lambda m: m.update(step_length=None)), ["step_length"], "manifest.json"),
    ("experiment_number", manifest(lambda m: m.update(experiment=3)), ["experiment", "string"], "manifest.json"),
    ("experiment_other", manifest(lambda m: m.update(experiment="other")), ["'other'", "'smoke'"], "manifest.json"),
    ("files_a_list", manifest(lambda m: m.update(files=list(m["files"]))), ["files", "object", "list"], "manifest.json"),
    ("vehicles_a_list", manifest(lambda m: m.update(vehicles=list(m["vehicles"]))), ["vehicles", "object"], "manifest.json"),
    ("file_entry_a_number", manifest(lambda m: m["files"].update({CSV: 3})), [f"files.{CSV}", "object"], "manifest.json"),
    ("file_vehicle_a_number", manifest(lambda m: m["files"][CSV].update(vehicle=3)), [f"files.{CSV}.vehicle"], "manifest.json"),
    ("file_vehicle_a_path", manifest(lambda m: m["files"][CSV].update(vehicle="../a1")), [f"files.{CSV}.vehicle", "plain name"],
     "manifest.json"),
    ("file_rows_a_string", manifest(lambda m: m["files"][CSV].update(rows="many")), [f"files.{CSV}.rows", "integer"], "manifest.json"),
    ("file_name_mismatch", manifest(lambda m: m["files"][CSV].update(scenario="brake")), [f"files.{CSV}", "does not match"],
     "manifest.json"),
    ("file_role_unknown", manifest(lambda m: m["files"][CSV].update(role="dev", roles="dev")), [f"files.{CSV}", "role"],
     "manifest.json"),
    ("vehicle_spec_a_number", manifest(lambda m: m["vehicles"].update(a1=3)), ["vehicles.a1", "object"], "manifest.json"),
    ("vehicle_train_a_string", manifest(lambda m: m["vehicles"]["a1"].update(train="cruise")), ["vehicles.a1.train", "list"],
     "manifest.json"),
    ("vehicle_class_a_number", manifest(lambda m: m["vehicles"]["a1"].update({"class": 1})), ["vehicles.a1.class", "string"],
     "manifest.json"),
    ("csv_not_utf8", lambda f: (f / CSV).write_bytes((f / CSV).read_bytes().replace(b"\n0.300,", b"\n0.3\xff0,", 1)),
     ["line 5", "UTF-8"], CSV),
    ("csv_missing", raw(CSV, None), ["dataset file missing"], CSV),
    ("csv_a_folder", to_folder(CSV), ["is a folder"], CSV),
    ("csv_empty", raw(CSV, b""), ["empty file"], CSV),
    ("csv_header_column_missing", csv_lines(lambda ls: setitem(ls, 0, ls[0].replace("gap", "distance"))), ["line 1", "'gap'"], CSV),
    ("csv_nan", csv_lines(lambda ls: setitem(ls, 3, "nan" + ls[3][ls[3].index(","):])), ["line 4", "'time'", "NaN"], CSV),
    ("csv_not_a_number", csv_lines(lambda ls: setitem(ls, 2, ls[2].replace(",", ",x", 1))), ["line 3", "'leader_speed'"], CSV),
    ("csv_short_row", csv_lines(lambda ls: setitem(ls, 6, ls[6].rsplit(",", 1)[0])), ["line 7", "values"], CSV),
    ("csv_rows_differ_from_manifest", csv_lines(lambda ls: ls.pop()), ["data rows", "manifest.json says"], CSV),
    ("csv_time_step_off", csv_lines(lambda ls: setitem(ls, 5, "0.450" + ls[5][ls[5].index(","):])), ["line 6", "'time'", "step"],
     CSV),
    ("csv_negative_speed", csv_lines(lambda ls: setitem(ls, 4, ",".join(ls[4].split(",")[:3] + ["-1.0"] + ls[4].split(",")[4:]))),
     ["line 5", "'speed'", "negative"], CSV),
]


@pytest.mark.parametrize("name, mutate, names, file", CASES, ids=[c[0] for c in CASES])
def test_bad_data(smoke_folder, tmp_path, name, mutate, names, file):
    folder = tmp_path / "data"
    shutil.copytree(smoke_folder, folder)
    mutate(folder)
    before = snapshot(folder)
    with pytest.raises(DataError) as caught:
        load_experiment(folder, "smoke")
    message = str(caught.value)
    assert "\n" not in message
    for part in [str(folder / file), *names]:
        assert part in message, f"{part!r} not in: {message}"
    assert snapshot(folder) == before


def test_utf8_bom_is_accepted(smoke_folder, tmp_path):
    """Excel writes a BOM before the header: a dataset and a manifest with one read as without."""
    folder = tmp_path / "data"
    shutil.copytree(smoke_folder, folder)
    for name in (CSV, "manifest.json"):
        (folder / name).write_bytes(b"\xef\xbb\xbf" + (folder / name).read_bytes())
    plain = load_experiment(smoke_folder, "smoke")
    with_bom = load_experiment(folder, "smoke")
    assert (with_bom.vehicles["a1"].train["cruise"].speed == plain.vehicles["a1"].train["cruise"].speed).all()
