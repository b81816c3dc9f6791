"""The hostile corpus (``tests/data/hostile/cases.json``, issue 25): every command that reads a
file runs on every case of its kind, in one process (``hostile_runner.py``, a watchdog per
run). Each run must end with the case's exit code and one ``shert: error:`` line holding its
words, before any work; every input file is hashed before and after (nothing may change, no
output may appear). The scan and parameter cases are also the rows of one batch run, which
must record each with the same words."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.inputs.params import save_body_params
from shert_addon.devkit.subjects import make_subject
from test_cli import write_obj
from test_hostile_input import run_batch

CORPUS = Path(__file__).resolve().parent / "data" / "hostile"
SPEC = json.loads((CORPUS / "cases.json").read_text())
FAST = [c for c in SPEC["cases"] if not c.get("slow")]
SLOW = [c for c in SPEC["cases"] if c.get("slow")]
REFUSAL_S = 20  # a bound on a refusal's run (the test's guard against a hang, not a speed figure)
WORK_STARTED = ("finding landmarks", "trying start poses", "casting rays", "completing holes")  # progress lines


def tiny_png(width: int = 4, height: int = 4) -> bytes:
    """A grey RGB PNG (stdlib only)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\0" + b"\x80" * (3 * width) for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def make_work(work: Path, files: Path, body) -> None:
    """The generated inputs: a person's scan and its parameters, that scan turned upside down and
    lying, and the files the input-versus-output cases name (copies, links, sidecars)."""
    subject = make_subject(body, seed=7, scan_triangles=20_000)
    v, f = subject.scan.vertices, subject.scan.faces
    write_obj(work / "person.obj", v, f)
    write_obj(work / "upside_down.obj", v * [-1.0, 1.0, -1.0], f)
    write_obj(work / "lying.obj", v @ np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T, f)
    save_body_params(work / "params.json", subject.params, body)
    person = (work / "person.obj").read_text()
    shutil.copy(work / "person.obj", work / "S.obj")
    shutil.copy(files / "glb_truncated.glb", work / "S.glb")
    shutil.copy(files / "ply_overflow_ascii.ply", work / "S.ply")
    shutil.copy(files / "ply_overflow_ascii.ply", work / "-dash.ply")
    shutil.copy(work / "params.json", work / "P.json")
    wrist = json.dumps({"wrist.L": [float(x) for x in v.mean(axis=0)]})
    (work / "L.json").write_text(wrist)
    (work / "R_params.json").write_text(wrist)
    (work / "link.obj").symlink_to(work / "S.obj")
    os.link(work / "S.obj", work / "hard.obj")
    (work / "T.obj").write_text("mtllib R.mtl\n" + person)
    (work / "R.mtl").write_text("newmtl skin\n")
    (work / "U.obj").write_text("mtllib U.mtl\n" + person)
    (work / "U.mtl").write_text("newmtl skin\nmap_Kd out_obj/U_shert_texture.png\n")
    (work / "out_obj").mkdir()
    (work / "out_obj" / "U_shert_texture.png").write_bytes(tiny_png())
    for name in ("R.blend", "D.blend"):
        shutil.copy(files / "fake_result.blend", work / name)
    (work / "R_link.glb").symlink_to(work / "R.blend")
    (work / "photo.glb").write_bytes(tiny_png())  # an image, whatever its name says
    camera = json.loads((files / "cameras_good.json").read_text())
    camera["cameras"][0]["image"] = "photo.glb"
    (work / "C.json").write_text(json.dumps(camera))
    (work / "M.glb").write_bytes(b"not a motion")
    (work / "w.pt").write_bytes(b"not weights")
    (work / "manifest_self.csv").write_text("scan,id\nbatch_out/a/result.glb,a\n")
    (work / "batch_out" / "a").mkdir(parents=True)
    (work / "batch_out" / "a" / "result.glb").write_bytes(b"a scan someone put here")
    (work / "batch_out2").mkdir()
    (work / "batch_out2" / "summary.csv").write_text("scan\nperson.obj\n")


def digest(*folders: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest()
            for folder in folders for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}


def expand(argv: list[str], case: dict, places: dict, out: str) -> list[str]:
    given = case.get("input", "")
    source = places["work"] / given[4:] if given.startswith("gen:") else places["corpus"] / given
    values = {"input": str(source), "files": str(places["files"]), "work": str(places["work"]), "out": out}
    return [a.format(**values) for a in argv]


def runs_of(cases: list[dict], places: dict, timeout: int) -> list[dict]:
    """One runner case per (case, command of its kind)."""
    runs = []
    for case in cases:
        commands = [case["argv"]] if case["kind"] == "argv" else SPEC["kinds"][case["kind"]]
        for k, argv in enumerate(commands):
            out = str(places["out"] / f"{case['name']}-{k}")
            run = {"name": f"{case['name']}#{k}", "argv": expand(argv, case, places, out), "timeout": timeout}
            if case.get("cwd"):
                run["cwd"] = str(places[case["cwd"]])
            runs.append(run)
    return runs


def batch_manifest(places: dict) -> Path:
    """One batch row per scan and parameters case (id: the case's name)."""
    rows = ["id,scan,params"]
    for case in FAST:
        if case["kind"] not in SPEC["batch"]:
            continue
        source = str(places["corpus"] / case["input"])
        scan, params = (source, places["work"] / "params.json") if case["kind"] == "scan" else \
            (places["work"] / "person.obj", source)
        rows.append(f"{case['name'].replace('_', '-')},{scan},{params}")
    path = places["work"] / "corpus_manifest.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def places(tmp_path_factory, anny_body) -> dict:
    root = tmp_path_factory.mktemp("corpus")
    places = {"corpus": root / "corpus", "work": root / "work", "out": root / "out"}
    shutil.copytree(CORPUS, places["corpus"])
    places["files"] = places["corpus"] / "files"
    places["work"].mkdir()
    places["out"].mkdir()
    make_work(places["work"], places["files"], anny_body)
    return places


@pytest.fixture(scope="module")
def fast_runs(places) -> tuple[dict, dict, dict]:
    before = digest(places["corpus"], places["work"])
    runs = runs_of(FAST, places, REFUSAL_S * 3)
    manifest = batch_manifest(places)
    batch_out = places["work"] / "corpus_batch"
    runs.append({"name": "corpus batch", "argv": ["batch", str(manifest), "--out", str(batch_out), "--texture", "64"],
                 "timeout": 300})
    results = run_batch(places["out"], runs, "corpus")
    after = digest(places["corpus"], places["work"])
    return results, before, after


def assert_ends_as_said(result: dict, case: dict) -> None:
    assert result["code"] == case.get("code", 2), result
    lines = [line for line in result["stderr"].splitlines() if line.startswith("shert: error:")]
    assert len(lines) == 1, result["stderr"][-3000:]
    line = lines[0].lower()
    assert "traceback" not in result["stderr"].lower() and "internal error" not in line and "errno" not in line, line
    missing = [w for w in case["words"] if w.lower() not in line]
    assert not missing, f"{lines[0]} lacks {missing}"


@pytest.mark.parametrize("case", FAST, ids=[c["name"] for c in FAST])
def test_every_command_refuses_the_case_as_said(fast_runs, places, case):
    results, _, _ = fast_runs
    n = 1 if case["kind"] == "argv" else len(SPEC["kinds"][case["kind"]])
    for k in range(n):
        result = results[f"{case['name']}#{k}"]
        assert_ends_as_said(result, case)
        started = [w for w in WORK_STARTED if w in result["stderr"]]
        assert not started, (started, result)  # refused before the work, not after it
    leftovers = [p.name for p in places["out"].glob(f"{case['name']}-*")]
    assert not leftovers, leftovers


def test_no_input_changed_and_nothing_was_left(fast_runs, places):
    _, before, after = fast_runs
    assert after.keys() >= before.keys()
    changed = [p for p in before if before[p] != after[p]]
    assert not changed, changed
    new = sorted(set(after) - set(before))
    assert all("corpus_batch" in p or p.endswith("corpus_manifest.csv") for p in new), new
    assert not [p for p in places["out"].iterdir() if not p.name.startswith(".")]


def test_the_batch_records_every_case_as_said(fast_runs, places):
    results, _, _ = fast_runs
    result = results["corpus batch"]
    assert result["code"] == 0, result["stderr"][-3000:]
    summary = json.loads(result["stdout"])
    rows = [c for c in FAST if c["kind"] in SPEC["batch"]]
    assert summary["scans"] == len(rows) and summary["failed"] == len(rows), summary
    for case in rows:
        row = case["name"].replace("_", "-")
        error = summary["failures"][row].lower()
        missing = [w for w in case["words"] if w.lower() not in error]
        assert not missing, f"{row}: {error} lacks {missing}"
        failed = json.loads((places["work"] / "corpus_batch" / row / "failed.json").read_text())
        assert failed["error"] == summary["failures"][row]
        assert not (places["work"] / "corpus_batch" / row / "report.json").exists()


def test_the_corpus_is_small_and_complete():
    """Small committed files; every file is used by a case, every case's file exists."""
    files = sorted((CORPUS / "files").iterdir())
    assert sum(p.stat().st_size for p in files) < 256 * 1024
    named = {c["input"] for c in SPEC["cases"] if "input" in c}
    used = named | {a for c in SPEC["cases"] for a in c.get("argv", [])} | {
        a for argv in SPEC["kinds"].values() for cmd in argv for a in cmd}
    text = json.dumps(sorted(used))
    unused = [p.name for p in files if p.name not in text and p.name != "gltf_nan.bin"]
    assert not unused, unused
    assert all((CORPUS / n).is_file() for n in named if not n.startswith("gen:"))
    assert len({c["name"] for c in SPEC["cases"]}) == len(SPEC["cases"])


@pytest.mark.slow
def test_scans_lying_or_upside_down_are_said_after_the_fit(places):
    """A fit starts from a standing body: an upside-down or lying scan fits poorly, and that is
    what the refusal says (not the units, not the body parameters)."""
    before = digest(places["corpus"], places["work"])
    results = run_batch(places["out"], runs_of(SLOW, places, 240), "corpus_slow")
    for case in SLOW:
        for k in range(len(SPEC["kinds"][case["kind"]])):
            assert_ends_as_said(results[f"{case['name']}#{k}"], case)
    assert digest(places["corpus"], places["work"]) == before
