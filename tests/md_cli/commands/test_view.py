"""md view: the gallery's data for each kind of folder, its files, --serve, and the page in
a real browser (headless Chromium, from file://, offline)."""

from __future__ import annotations

import base64
import html
import io
import json
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from md_cli.gallery.build import NC_POINTS
from md_cli.main import build_cli
from mdcore import get
from mdcore.eval.surface_quality import surface_quality
from mdcore.geometry.mesh_io import load_mesh
from mdcore.records.manifest import Manifest, failed_entry, ok_entry, sha256_of
from mdcore.records.record import GridRecord, load_record, record_to_mesh, save_record
from mdcore.train.logs import read_metrics

CHROMIUM = shutil.which("chromium")
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium: apt-get install -y --no-install-recommends chromium (docs/viewing.md)",
)
#: headless Chromium with WebGL on the CPU (SwiftShader), Chromium's own background requests
#: off, and every host name unresolvable: a request of the page off its folder fails (and is
#: logged) instead of reaching the network
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",  # CI runs as root, which Chromium's sandbox refuses
    "--disable-gpu-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",  # software WebGL: Chromium no longer falls back to it alone
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--disable-background-networking",
    "--no-first-run",
    "--hide-scrollbars",
    "--enable-logging=stderr",
    "--v=0",
)
#: what SwiftShader says of itself in the console (a read-back stalls a GPU): not the page's
DRIVER_NOTE = "GL Driver Message"
#: the one URL the vendored three.js holds: the XHTML namespace of createElementNS, no request
THREE_URLS = {"http://www.w3.org/1999/xhtml"}
#: a screenshot: the viewer (full window) of 800 x 600 px, after the mesh has loaded
SCREEN = ("--window-size=800,600", "--virtual-time-budget=10000")


@pytest.fixture(scope="module")
def cli():
    return build_cli()


def view(cli, path, out, *args):
    result = CliRunner().invoke(
        cli, ["view", str(path), "--out", str(out), "--device", "cpu", "--views", "8", *args]
    )
    assert result.exit_code == 0, result.output
    return result


def page_data(folder: Path) -> dict:
    """The JSON the page reads, from OUT/index.html."""
    found = re.search(
        r'<script type="application/json" id="md-gallery">(.*?)</script>',
        (folder / "index.html").read_text(encoding="utf-8"),
        re.S,
    )
    return json.loads(found[1])


def glb_faces(script: Path) -> int:
    """Faces of the GLB inside a gallery's mesh script, as trimesh decodes it."""
    found = re.fullmatch(r'mdGalleryMesh\("([^"]+)","([A-Za-z0-9+/=]+)"\);\n', script.read_text())
    assert found and found[1] == f"meshes/{script.name}"
    loaded = trimesh.load(io.BytesIO(base64.b64decode(found[2])), file_type="glb", force="mesh")
    return len(loaded.faces)


def png_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


@pytest.fixture(scope="module")
def tiny_samples(cli, tiny_unet_run, tmp_path_factory):
    """3 samples of the tiny run, and a 4th line of a sample with no surface."""
    out = tmp_path_factory.mktemp("tiny-samples")
    result = CliRunner().invoke(
        cli,
        ["sample", str(tiny_unet_run), "--n", "3", "--steps", "4", "-o", str(out)]
        + ["--device", "cpu", "--no-preview"],
    )
    assert result.exit_code == 0, result.output
    empty = {"index": 3, "seed": 3, "sampler": "dpm-solver-pp", "steps": 4, "faces": 0}
    with (out / "samples.jsonl").open("a") as log:
        log.write(json.dumps({**empty, "mesh": None, "record": "sample_0003.safetensors"}) + "\n")
    return out


@pytest.fixture(scope="module")
def tiny_gallery(cli, tiny_samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny-gallery") / "view"
    view(cli, tiny_samples, out)
    return out


def test_a_sample_set_shows_every_sample_with_its_settings(tiny_samples, tiny_gallery):
    lines = [json.loads(t) for t in (tiny_samples / "samples.jsonl").read_text().splitlines()]
    data = page_data(tiny_gallery)
    assert data["kind"] == "samples" and data["frames"] == 8 and data["panes"] == 1
    assert data["about"] == f"4 samples in {tiny_samples} · dpm-solver-pp, 4 steps"
    assert [e["title"] for e in data["entries"]] == [f"sample {i}" for i in range(4)]
    for line, entry in zip(lines, data["entries"], strict=True):
        fields = entry["fields"]
        assert {k: fields[k] for k in ("seed", "sampler", "steps", "faces")} == {
            k: line[k] for k in ("seed", "sampler", "steps", "faces")
        }
        assert entry["caption"] == f"seed {line['seed']}"
        (pane,) = entry["panes"]
        assert pane["label"] == "sample" and pane["faces"] == line["faces"]
        if line["mesh"] is None:
            assert pane == {
                "label": "sample",
                "mesh": None,
                "faces": 0,
                "note": "empty: no surface",
            }
            assert entry["thumb"] is None
            continue
        mesh = trimesh.load(tiny_samples / line["mesh"])  # vertices merged, as md reads meshes
        assert fields["vertices"] == len(mesh.vertices)
        assert glb_faces(tiny_gallery / pane["mesh"]) == line["faces"] > 0
        # 8 frames of 160 px side by side
        assert png_size(tiny_gallery / entry["thumb"]) == (8 * 160, 160)


def test_a_dataset_shows_each_fit_beside_its_source(cli, tmp_path):
    data_folder = balls_dataset(tmp_path)
    view(cli, data_folder, tmp_path / "view")
    data = page_data(tmp_path / "view")
    assert data["kind"] == "dataset" and data["panes"] == 2
    assert data["about"] == f"3 shapes fitted into {data_folder}: 2 ok, 1 failed"
    ok, _, failed = data["entries"]
    assert ok["title"] == "ball_0" and ok["caption"] == "chamfer 1.00e-03"
    assert [p["label"] for p in ok["panes"]] == ["source", "fit"]
    fields = ok["fields"]
    assert list(fields)[:6] == [
        "source",
        "status",
        "chamfer",
        "chamfer_unfitted",
        "seconds",
        "record",
    ]
    assert (fields["chamfer"], fields["chamfer_unfitted"], fields["status"]) == (1e-3, 0.02, "ok")
    source = load_mesh(tmp_path / "sources" / "ball_0.obj")
    fit = record_to_mesh(
        load_record(data_folder / "ball_0.safetensors"), get("extractor", "marching-tets")()
    )
    assert (fields["source faces"], fields["fit faces"]) == (source.num_faces, fit.num_faces)
    quality = surface_quality(fit, source, points=NC_POINTS)
    assert fields["NC"] == round(quality.normal_consistency, 4) and 0.7 < fields["NC"] <= 1
    assert [p["faces"] for p in ok["panes"]] == [source.num_faces, fit.num_faces]
    assert glb_faces(tmp_path / "view" / ok["panes"][1]["mesh"]) == fit.num_faces
    assert png_size(tmp_path / "view" / ok["thumb"]) == (8 * 2 * 160, 160)  # source | fit
    assert failed["fields"]["status"] == "failed" and failed["caption"] == "failed"
    assert failed["fields"]["error"] == "fit failed: it diverged"
    assert "NC" not in failed["fields"] and "chamfer" not in failed["fields"]
    assert failed["panes"][1] == {
        "label": "fit",
        "mesh": None,
        "faces": 0,
        "note": "the fit failed",
    }
    assert failed["panes"][0]["mesh"] is not None  # the source is still shown


def balls_dataset(folder: Path) -> Path:
    """A dataset of two R=8 fits of spheres (the sphere's inside marked in the grid, as a
    fit would) beside their source meshes, and a third sphere whose fit failed."""
    grid = get("grid", "bcc")(resolution=8)
    (folder / "sources").mkdir()
    data = folder / "data"
    manifest = Manifest(data)
    inside = np.linalg.norm(grid.verts, axis=1) < 0.45  # load_mesh normalises to radius 0.45
    for i in range(3):
        source = folder / "sources" / f"ball_{i}.obj"
        trimesh.creation.icosphere(subdivisions=2, radius=1.0 + i).export(source)
        record = f"ball_{i}.safetensors"
        if i == 2:
            manifest.append(
                failed_entry(str(source), sha256_of(source), record, "fit failed: it diverged")
            )
            continue
        state = GridRecord(
            sdf=torch.from_numpy(np.where(inside, -1.0, 1.0).astype(np.float32)),
            deform=torch.zeros(grid.num_verts, 3),
            grid=grid.name,
            resolution=8,
            deform_scale=1.0,
        )
        digest = save_record(data / record, state)
        metrics = {"chamfer": 1e-3 * (i + 1), "chamfer_unfitted": 0.02, "seconds": 1.5}
        manifest.append(ok_entry(str(source), sha256_of(source), record, digest, **metrics))
    return data


def test_a_run_shows_its_loss_and_says_how_to_sample_it(cli, tiny_unet_run, tmp_path):
    view(cli, tiny_unet_run, tmp_path / "view")
    data = page_data(tmp_path / "view")
    rows = read_metrics(tiny_unet_run)
    assert data["kind"] == "run" and data["entries"] == [] and rows
    assert data["loss"] == {"step": [r.step for r in rows], "loss": [r.loss for r in rows]}
    assert data["about"] == f"unet3d (tiny) on bcc-8, {rows[-1].step} steps"
    assert data["note"] == (
        f"This run has no samples yet: md sample {tiny_unet_run} --n 16 -o "
        f"{tiny_unet_run / 'samples'} makes some, and md view {tiny_unet_run} then shows them "
        "here."
    )


def test_a_run_shows_the_newest_sample_set_in_its_folder(
    cli, tiny_unet_run, tiny_samples, tmp_path
):
    run = tmp_path / "run"  # config.json and metrics.csv are all md view reads of a run
    run.mkdir()
    for name in ("config.json", "metrics.csv"):
        shutil.copy(tiny_unet_run / name, run / name)
    shutil.copytree(tiny_samples, run / "older")
    lines = (tiny_samples / "samples.jsonl").read_text().splitlines()
    shutil.copytree(tiny_samples, run / "newer")
    (run / "newer" / "samples.jsonl").write_text("\n".join(lines[:2]) + "\n")
    view(cli, run, tmp_path / "view")
    data = page_data(tmp_path / "view")
    assert [e["title"] for e in data["entries"]] == ["sample 0", "sample 1"]
    assert data["note"] == f"samples: {run / 'newer'}, the newest sample set in the run folder"
    assert data["loss"]["step"] == [r.step for r in read_metrics(run)]


def test_a_folder_of_meshes_shows_each_with_what_md_shapes_says_of_it(cli, tmp_path):
    shapes = tmp_path / "shapes"
    result = CliRunner().invoke(cli, ["shapes", "--family", "mug", "--n", "2", "-o", str(shapes)])
    assert result.exit_code == 0, result.output
    (shapes / "more").mkdir()
    trimesh.creation.box().export(shapes / "more" / "box.ply")
    (shapes / ".hidden").mkdir()
    trimesh.creation.box().export(shapes / ".hidden" / "skipped.obj")
    view(cli, shapes, tmp_path / "view")
    data = page_data(tmp_path / "view")
    assert data["kind"] == "meshes" and data["about"] == f"3 meshes in {shapes}"
    titles = ["more/box.ply", "mug_0000.obj", "mug_0001.obj"]
    assert [e["title"] for e in data["entries"]] == titles
    box, mug, _ = data["entries"]
    assert box["fields"] == {"file": "more/box.ply", "faces": 12, "vertices": 8}
    assert box["caption"] == "" and glb_faces(tmp_path / "view" / box["panes"][0]["mesh"]) == 12
    params = json.loads((shapes / "params.jsonl").read_text().splitlines()[0])
    assert mug["caption"] == "mug"
    expected = {k: params[k] for k in ("family", "index", "seed", "split")}
    assert {k: mug["fields"][k] for k in expected} == expected
    assert json.loads(mug["fields"]["params"]) == json.loads(json.dumps(params["params"]))
    assert mug["fields"]["faces"] == len(trimesh.load(shapes / "mug_0000.obj").faces)


def test_a_mesh_that_cannot_be_read_is_said_and_the_rest_is_shown(cli, tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "broken.obj").write_bytes(b"")
    trimesh.creation.box().export(meshes / "box.obj")
    result = view(cli, meshes, tmp_path / "view")
    why = f"{meshes / 'broken.obj'}: empty file (0 bytes)"
    assert f"md view: broken.obj: {why}\n" in result.stderr
    box, broken = page_data(tmp_path / "view")["entries"]
    assert broken["panes"] == [{"label": "mesh", "mesh": None, "faces": 0, "note": why}]
    assert broken["thumb"] is None and box["panes"][0]["faces"] == 12


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: None, "{p} does not exist: give a folder md wrote"),
        (lambda p: p.write_text("x"), "{p} is a file: give a folder md wrote"),
        (
            lambda p: p.mkdir(),
            "{p} holds no samples.jsonl, manifest.jsonl, config.json or mesh file",
        ),
    ],
    ids=["missing", "file", "empty folder"],
)
def test_a_path_md_cannot_show_is_one_line(cli, tmp_path, make, message):
    path = tmp_path / "thing"
    make(path)
    result = CliRunner().invoke(cli, ["view", str(path), "-o", str(tmp_path / "view")])
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: {message.format(p=path)}")
    assert len(result.output.splitlines()) == 1 and not (tmp_path / "view").exists()


def test_out_is_a_new_folder_or_an_earlier_gallery_to_replace(cli, tiny_samples, tmp_path):
    out = tmp_path / "view"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = CliRunner().invoke(cli, ["view", str(tiny_samples), "-o", str(out)])
    assert result.exit_code == 1 and result.output == (
        f"Error: --out {out} holds files that are not a gallery; give a new or empty folder "
        "(md view replaces the whole folder)\n"
    )
    (out / "notes.txt").unlink()  # empty: taken
    view(cli, tiny_samples, out)
    (out / "stale.js").write_text("from before")
    result = CliRunner().invoke(cli, ["view", str(tiny_samples), "-o", str(out)])
    assert (
        result.exit_code == 1
        and "already holds a gallery; give another --out, or " in result.output
    )
    view(cli, tiny_samples, out, "--overwrite")
    assert not (out / "stale.js").exists() and (out / "index.html").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["view"]  # no temp folder left
    for args, message in (
        ([], "Error: give --out FOLDER to write the gallery into, or --serve to serve it\n"),
        (
            ["-o", "g.html"],
            "Error: --out g.html: give a folder; md view writes index.html and its files into it\n",
        ),
    ):
        result = CliRunner().invoke(cli, ["view", str(tiny_samples), *args])
        assert (result.exit_code, result.output) == (1, message)


#: a reference of HTML or CSS to another file: src=, href=, url(), @import
REFERENCE = re.compile(
    r"""(?:src|href)\s*=\s*["']([^"']*)["']|url\(\s*["']?([^"')]*)|@import\s+["']([^"']+)"""
)
#: anything that names a host: a scheme with //, or a scheme-relative //host (not after a
#: backslash: ``\/\/`` is two slashes in a regular expression of the minified three.js)
EXTERNAL = re.compile(
    r"""[a-z][a-z0-9+.-]*://[\w/.~-][^\s"'`)]*|(?<![:/\\\w])//[a-z0-9.-]+\.[a-z]{2,}""", re.I
)


def test_the_page_names_no_file_outside_its_folder(tiny_gallery):
    page = (tiny_gallery / "index.html").read_text()
    scripts = re.findall(r"<script[^>]*\ssrc=\"([^\"]+)\"", page)
    assert scripts == ["viewer/three/three.min.js", "viewer/gallery.js"]  # three.js, then ours
    ours = [tiny_gallery / "index.html", *(tiny_gallery / "viewer").glob("gallery.*")]
    for path in ours:
        text = path.read_text()
        for reference in filter(
            None, (part for found in REFERENCE.findall(text) for part in found)
        ):
            assert (tiny_gallery / reference).is_file(), f"{path.name} names {reference}"
        assert EXTERNAL.findall(text) == [], path.name
        assert "fetch(" not in text and "import(" not in text and "XMLHttpRequest" not in text
    vendored = (tiny_gallery / "viewer" / "three" / "three.min.js").read_text()
    assert set(EXTERNAL.findall(vendored)) == THREE_URLS
    assert "@license" in vendored and (tiny_gallery / "viewer" / "three" / "LICENSE").is_file()
    data = page_data(tiny_gallery)
    for entry in data["entries"]:
        files = [entry["thumb"], *(pane["mesh"] for pane in entry["panes"])]
        assert all((tiny_gallery / name).is_file() for name in files if name is not None)


def test_the_url_check_sees_what_it_must():
    """The patterns above catch a CDN script and a font of scheme-relative URL, not a
    regular expression about URLs or a comment that names file://."""
    text = (
        '<script src="https://cdn.example.com/three.js"></script>'
        " @font-face { src: url(//fonts.example.org/a.woff2) }"
    )
    assert EXTERNAL.findall(text) == ["https://cdn.example.com/three.js", "//fonts.example.org"]
    assert [p for found in REFERENCE.findall(text) for p in found if p] == [
        "https://cdn.example.com/three.js",
        "//fonts.example.org/a.woff2",
    ]
    assert EXTERNAL.findall(r"/^(https?:)?\/\//i.test(url) // see file://, or the docs") == []


def chromium(tmp_path: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    command = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args, url]
    return subprocess.run(command, capture_output=True, text=True, timeout=180)


def console_lines(stderr: str) -> list[str]:
    """What the page said in the console (Chromium logs it to stderr), SwiftShader's notes
    left out."""
    said = re.findall(r":CONSOLE[:(]\d*\)?\] (.*)", stderr)
    return [line for line in said if DRIVER_NOTE not in line]


def page_requests(netlog: Path) -> list[str]:
    """URLs the page asked the network for, from Chromium's net log: requests with an
    initiator (Chromium's own, which have none, left out). file:// loads are no requests."""
    log = json.loads(netlog.read_text())
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    begun = [e.get("params", {}) for e in log["events"] if e["type"] == start]
    return [p["url"] for p in begun if "url" in p and p.get("initiator") != "not an origin"]


@needs_chromium
def test_chromium_opens_the_gallery_from_disk_offline(tiny_gallery, tmp_path):
    """selftest=1 opens every shape as a click would: each mesh loads and decodes, no
    console error, no request off the folder; then a screenshot of the viewer is a shape,
    not an empty stage."""
    index = (tiny_gallery / "index.html").as_uri()
    netlog = tmp_path / "net.json"
    opened = chromium(
        tmp_path,
        f"{index}?selftest=1",
        f"--log-net-log={netlog}",
        "--virtual-time-budget=30000",
        "--dump-dom",
    )
    found = re.search(r'<pre id="md-selftest">(.*?)</pre>', opened.stdout)
    assert found, f"the self-test did not finish:\n{opened.stderr[-3000:]}"
    report = json.loads(html.unescape(found[1]))
    data = page_data(tiny_gallery)
    meshes = {p["mesh"]: p["faces"] for e in data["entries"] for p in e["panes"] if p["mesh"]}
    assert report["entries"] == 4 and report["meshes"] == report["decoded"] == len(meshes) == 3
    assert report["faces"] == meshes
    assert report["problems"] == [] and report["resources"] == []
    assert console_lines(opened.stderr) == []
    assert page_requests(netlog) == []

    from PIL import Image

    spread = {}
    for shown in (0, 3):  # sample 3 has no surface: an empty stage, what a broken viewer shows
        shot = tmp_path / f"viewer-{shown}.png"
        url = f"{index}?open={shown}&full=1"
        taken = chromium(tmp_path, url, f"--screenshot={shot}", *SCREEN)
        assert shot.is_file(), taken.stderr[-3000:]
        assert console_lines(taken.stderr) == []
        grey = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
        spread[shown] = grey[150:450, 200:600].std()  # the stage's middle: the shape's place
    assert spread[0] > 12 and spread[3] < 1, f"grey-level spread of the viewer: {spread}"


@needs_chromium
def test_the_browser_checks_see_a_request_off_the_folder(tmp_path):
    """What the test above asserts empty is not empty for a page that fetches an image."""
    page = tmp_path / "page.html"
    page.write_text('<img src="https://example.com/a.png"><script>console.error("boom")</script>')
    netlog = tmp_path / "net.json"
    opened = chromium(
        tmp_path,
        page.as_uri(),
        f"--log-net-log={netlog}",
        "--virtual-time-budget=3000",
        "--dump-dom",
    )
    assert page_requests(netlog) == ["https://example.com/a.png"]
    assert console_lines(opened.stderr) == ['"boom", source: ' + page.as_uri() + " (1)"]


def test_serve_serves_the_gallery_on_localhost_until_ctrl_c(tiny_samples):
    server = subprocess.Popen(
        [sys.executable, "-m", "md_cli.main", "view", str(tiny_samples), "--serve", "--port", "0"]
        + ["--device", "cpu", "--views", "4"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C as a terminal delivers it: a background job (CI, nohup) inherits SIGINT
        # ignored, and Python then raises no KeyboardInterrupt in the child
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        lines = []
        while not (lines and lines[-1].startswith("serving ")):
            line = server.stdout.readline()
            assert line, f"md view ended: {server.stderr.read()}"
            lines.append(line)
        found = re.fullmatch(
            r"serving (\S+) at (http://127\.0\.0\.1:\d+/index\.html) \(Ctrl-C stops\)\n", lines[-1]
        )
        folder, url = Path(found[1]), found[2]
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert 'id="md-gallery"' in page
        mesh = page_data(folder)["entries"][0]["panes"][0]["mesh"]
        script = urllib.request.urlopen(url.replace("index.html", mesh), timeout=10).read()
        assert script == (folder / mesh).read_bytes()
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=30) == 0
        assert not folder.parent.exists()  # the temp folder went with the server
    finally:
        if server.poll() is None:
            server.kill()
