"""eigenlight.dask on a LocalCluster of two worker processes: the models are
the command line's, byte for byte; a failed dataset does not stop the rest;
a second run skips what the first finished."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import distributed
import pytest

import eigenlight as el
import eigenlight.dask as eld
from test_eigenlight import cli


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """Three small datasets (8-bit cross-validated, float, JPEG with fixed
    settings) and a broken one (its light file names a missing image)."""
    root = tmp_path_factory.mktemp("collection")
    cli("render-olat", "-o", root / "coin", "--scene", "relief", "--lights", "dome:12",
        "--format", "png", "--size", "20x16")
    cli("render-olat", "-o", root / "table", "--scene", "tabletop", "--lights", "dome:12",
        "--format", "exr", "--size", "18x14")
    cli("render-olat", "-o", root / "jar", "--scene", "tabletop", "--lights", "dome:9",
        "--format", "jpg", "--size", "16x12")
    broken = root / "broken"
    shutil.copytree(root / "jar", broken)
    (broken / "olat_004.jpg").unlink()
    return root


def test_no_client_says_how_to_make_one(collection):
    # First in this file: no test has made the cluster's client yet.
    with pytest.raises(ValueError, match="no Dask client"):
        eld.compress_datasets([collection / "jar"])
    # The model a task writes is compress_dataset's, run in this process.
    row = eld._compress_one(str(collection / "jar"), str(collection / "here.safetensors"), True,
                            {"components": 2, "choose": "off"})
    assert row["status"] == "done" and row["worker"] is None
    assert el.Model.load(collection / "here.safetensors").components == 2


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as c:
            yield c


def test_a_collection_compresses_to_the_clis_models(collection, client, tmp_path):
    datasets = [collection / "coin", collection / "broken", collection / "table" / "lights.lp",
                collection / "jar"]
    out = tmp_path / "models"
    seen = []
    t = time.perf_counter()
    rows = eld.compress_datasets(datasets, output_dir=out, as_dataframe=False,
                                 on_result=seen.append)
    first = time.perf_counter() - t
    assert [r["dataset"] for r in rows] == [str(d) for d in datasets]
    assert [r["status"] for r in rows] == ["done", "failed", "done", "done"]
    assert sorted(r["dataset"] for r in seen) == sorted(str(d) for d in datasets)
    assert list(rows[0]) == list(eld.COLUMNS)
    bad = rows[1]
    assert "olat_004.jpg" in bad["error"] and bad["error"].startswith("ValueError")
    assert not Path(bad["output"]).exists()
    assert {r["worker"] for r in rows} <= set(client.scheduler_info()["workers"])
    for r, name in zip(rows, ["coin", None, "lights", "jar"]):
        if name is None:
            continue
        assert r["output"] == str(out / f"{name}.safetensors")
        assert r["seconds"] > 0 and r["width"] > 0 and r["bytes_per_pixel"] > 0
        want = tmp_path / f"cli-{name}.safetensors"
        cli("compress", r["dataset"], "-o", want)
        assert Path(r["output"]).read_bytes() == want.read_bytes(), name

    # Resumable: finished models are skipped, the failed one is tried
    # again (and done, once its image is back).
    shutil.copy(collection / "jar" / "olat_004.jpg", collection / "broken" / "olat_004.jpg")
    stamp = (out / "coin.safetensors").stat().st_mtime_ns
    again = eld.compress_datasets(datasets, output_dir=out, as_dataframe=False)
    assert [r["status"] for r in again] == ["skipped", "done", "skipped", "skipped"]
    assert (out / "coin.safetensors").stat().st_mtime_ns == stamp
    assert (out / "broken.safetensors").read_bytes() == (out / "jar.safetensors").read_bytes()
    print(f"first run {first:.1f} s")


def test_options_and_outputs_are_checked_before_any_task(collection, client, tmp_path):
    # Beside the dataset by default; options as compress_dataset's.
    target = collection / "jar.safetensors"
    rows = eld.compress_datasets([collection / "jar"], components=2, choose="off",
                                 as_dataframe=False)
    assert rows[0]["status"] == "done" and rows[0]["output"] == str(target)
    assert rows[0]["components"] == 2
    want = tmp_path / "jar2.safetensors"
    cli("compress", collection / "jar", "-o", want, "--components", 2, "--choose", "off")
    assert target.read_bytes() == want.read_bytes()
    # A scheduler's address: a client made for the call.
    by_address = eld.compress_datasets([collection / "jar"], client=client.scheduler.address,
                                       as_dataframe=False)
    assert by_address[0]["status"] == "skipped"
    assert eld.model_path(collection / "coin" / "lights.lp") == str(collection / "coin" / "lights.safetensors")
    with pytest.raises(TypeError, match="colour"):
        eld.compress_datasets([collection / "jar"], colour="joint")
    with pytest.raises(ValueError, match="unknown quantize='u16'"):
        eld.compress_datasets([collection / "jar"], quantize="u16")
    with pytest.raises(ValueError, match="components=0"):
        eld.compress_datasets([collection / "jar"], components=0)
    with pytest.raises(ValueError, match="would both write"):
        eld.compress_datasets([collection / "coin" / "lights.lp", collection / "jar" / "lights.lp"],
                              output_dir=tmp_path)
    with pytest.raises(ValueError, match=r"\*\.safetensors"):
        eld.compress_datasets([collection / "jar"], outputs=[tmp_path / "jar.ptm"])
    # pandas, where it is installed, gets a DataFrame.
    try:
        import pandas
    except ImportError:
        with pytest.raises(ImportError, match="pandas"):
            eld.compress_datasets([collection / "jar"], as_dataframe=True)
    else:
        frame = eld.compress_datasets([collection / "jar"], as_dataframe=True)
        assert isinstance(frame, pandas.DataFrame) and list(frame.columns) == list(eld.COLUMNS)
        assert frame["status"].tolist() == ["skipped"]
    target.unlink()


@pytest.fixture(scope="module")
def big_dome(tmp_path_factory) -> Path:
    """A JPEG dome past 16 MiB of decoded samples: staged, read in bands."""
    root = tmp_path_factory.mktemp("big")
    cli("render-olat", "-o", root / "dome", "--scene", "relief", "--lights", "dome:12",
        "--format", "jpg", "--size", "400x300")
    return root / "dome"


def test_one_capture_in_row_tiles_is_the_clis_model(big_dome, client, tmp_path):
    options = dict(memory=16, choose="off", statistics_pixels=4000)
    want = tmp_path / "cli.safetensors"
    cli("compress", big_dome, "-o", want, "--memory", 16, "--choose", "off",
        "--statistics-pixels", 4000)
    out = tmp_path / "models" / "dome.safetensors"
    work = tmp_path / "work"
    work.mkdir()
    (work / "theirs.txt").write_text("the caller's own file")
    summary = eld.compress_tiled(big_dome, out, client=client, tiles=3, work_dir=work, **options)
    assert out.read_bytes() == want.read_bytes()
    assert summary["status"] == "done" and summary["output"] == str(out)
    assert summary["width"] == 400 and summary["lights"] == 12 and summary["bytes_per_pixel"] > 0
    steps = [s["step"] for s in summary["steps"]]
    assert steps == ["stage", "stage", "tile", "tile", "tile", "assemble"]
    assert sum(s["images"] for s in summary["steps"][:2]) == 12
    assert [s["first_row"] for s in summary["steps"][2:5]] == [0, 100, 200]
    # Both workers took part; the stage and the tiles are gone, and
    # nothing else in work_dir.
    assert len({s["worker"] for s in summary["steps"]}) == 2
    assert [f.name for f in work.iterdir()] == ["theirs.txt"]
    # Again: the model is there, skipped.
    again = eld.compress_tiled(big_dome, out, client=client, **options)
    assert again["status"] == "skipped" and again["steps"] == []
    assert not list(out.parent.glob("*.tiles-*"))


def test_a_tiled_capture_that_fails_says_why_and_leaves_nothing(big_dome, client, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(big_dome, broken)
    (broken / "olat_007.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "broken.safetensors"
    with pytest.raises(ValueError, match="olat_007.jpg"):
        eld.compress_tiled(broken, out, client=client, memory=16, choose="off")
    assert not out.exists()
    assert not list(tmp_path.glob("*.tiles-*"))
    with pytest.raises(ValueError, match=r"\*\.safetensors"):
        eld.compress_tiled(big_dome, tmp_path / "m.ptm", client=client)
    with pytest.raises(ValueError, match="tiles=0"):
        eld.compress_tiled(big_dome, out, client=client, tiles=0)
    with pytest.raises(TypeError, match="colour"):
        eld.compress_tiled(big_dome, out, client=client, colour="joint")


def test_a_task_left_running_after_a_failure_leaves_nothing(big_dome, tmp_path):
    """A tile task that runs on after the call removed its work folder (Dask
    cannot stop a running task) fails there; it makes no folder again."""
    gone = tmp_path / "removed-work"
    native = eld._native(dict(memory=16, choose="off"))
    with pytest.raises((ValueError, OSError), match="removed-work"):
        eld._tiled_tile(str(big_dome), native, None, "codes", 0, 10, str(gone / "tile-00000.bin"))
    assert not gone.exists()
    with pytest.raises((ValueError, OSError), match="removed-work"):
        eld._tiled_stage(str(big_dome), native, str(gone / "stage-codes.bin"), "codes", [0])
    assert not gone.exists()
