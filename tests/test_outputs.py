"""What semantify writes: --overwrite replaces only its own folders, replacement has no gap, one
run per output folder, and diverged or non-finite results are errors instead of garbage files."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from semantify.errors import BundleError, InputError
from tests.fixtures.cli import one_line_error, run_cli


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    from semantify.data.generate import generate_dataset
    from semantify.default_plugins.toy import ToyModel

    out = tmp_path_factory.mktemp("outputs") / "ds"
    generate_dataset(out, ToyModel(rings=12, segments=10), samples=40, scorer="measure", renderer=None, size=32)
    return out


def tiny_bundle(out: Path, seed: int = 0) -> Path:
    from tests.fixtures.apps import make_toy_bundle

    return make_toy_bundle(out, {"tall": 0, "wide hips": 2}, samples=64, epochs=2, seed=seed).path


def save_again(final: Path, seed: int = 1, overwrite: bool = True) -> Path:
    """A second tiny bundle saved over ``final`` with ``save_bundle`` (as train does)."""
    from semantify.default_plugins.toy import ToyModel
    from semantify.mapping.bundle import save_bundle
    from semantify.mapping.mapper import train_mapper

    model = ToyModel()
    c = model.spaces["shape"].sampler.sample(np.arange(32), seed)
    scores = c[:, [0, 2]] * 10.0
    result = train_mapper(scores, c, hidden=(8,), epochs=1, batch_size=16, lr=1e-3, seed=seed)
    return save_bundle(final, mapper=result, descriptors=["tall", "wide hips"], scores=scores,
                       model_reference=model.reference(), space="shape",
                       scorer_reference={"name": "measure", "options": {}}, overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# --overwrite replaces only what semantify wrote
# --------------------------------------------------------------------------------------------
def test_train_overwrite_onto_the_dataset_is_refused_and_keeps_it(toy_dataset):
    before = tree(toy_dataset)
    result = run_cli("train", str(toy_dataset), "--out", str(toy_dataset), "--descriptors", "height,hip girth",
                     "--epochs", "1", "--overwrite")
    one_line_error(result, "is a dataset", "--overwrite replaces only a bundle")
    assert tree(toy_dataset) == before


def test_overwrite_never_deletes_a_users_folder_or_file(tmp_path):
    users = tmp_path / "notes"
    users.mkdir()
    (users / "thesis.txt").write_text("three years of work")
    with pytest.raises(InputError, match="not a bundle") as info:
        save_again(users)
    assert "\n" not in str(info.value)
    assert (users / "thesis.txt").read_text() == "three years of work"
    a_file = tmp_path / "bundle.txt"
    a_file.write_text("mine")
    with pytest.raises(InputError, match="is a file"):
        save_again(a_file)
    assert a_file.read_text() == "mine"


def test_overwrite_refuses_a_bundle_holding_a_file_semantify_did_not_write(tmp_path):
    final = tiny_bundle(tmp_path / "b")
    (final / "my-notes.md").write_text("which sliders I liked")
    with pytest.raises(InputError, match="'my-notes.md', which semantify did not write"):
        save_again(final)
    assert (final / "my-notes.md").exists()


def test_overwrite_replaces_a_bundle_with_its_evaluation_folder(tmp_path):
    from semantify.mapping.bundle import load_bundle

    final = tiny_bundle(tmp_path / "b")
    (final / "evaluation").mkdir()
    (final / "evaluation" / "evaluation.json").write_text('{"format": "semantify-evaluation"}')
    old_weights = (final / "mapper.safetensors").read_bytes()
    save_again(final)
    assert (final / "mapper.safetensors").read_bytes() != old_weights
    assert load_bundle(final).descriptors == ["tall", "wide hips"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".b.")]  # no temp or old copy left


def test_evaluate_out_onto_a_users_folder_is_refused(tmp_path):
    bundle = tiny_bundle(tmp_path / "b")
    users = tmp_path / "results"
    users.mkdir()
    (users / "paper.tex").write_text("\\section{}")
    result = run_cli("evaluate", str(bundle), "--out", str(users), "--targets", "0", "--no-recover")
    one_line_error(result, "is not an evaluation", "evaluate --out replaces only an evaluation semantify wrote")
    assert (users / "paper.tex").exists() and not (users / "evaluation.json").exists()


def test_the_path_is_never_missing_while_a_bundle_is_replaced(tmp_path):
    final = tiny_bundle(tmp_path / "b")
    missing = []
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            if not (final / "mapper.json").exists():
                missing.append(time.perf_counter())

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        for seed in range(6):
            save_again(final, seed=seed)
    finally:
        stop.set()
        watcher.join()
    assert not missing


KILL_BETWEEN_RENAMES = """
import os, sys
import semantify.io.atomic as atomic
atomic._exchange = lambda a, b: False           # a file system without an atomic exchange
real = os.replace
calls = []
def replace(src, dst):
    real(src, dst)
    calls.append(dst)
    if len(calls) == 1 and ".old-" in str(dst):  # the old bundle was just set aside: die here
        os._exit(9)
atomic.os.replace = replace
sys.path.insert(0, sys.argv[2])
from tests.test_outputs import save_again
save_again(__import__("pathlib").Path(sys.argv[1]), seed=7)
"""


def test_a_kill_between_the_renames_leaves_the_old_bundle_to_come_back(tmp_path):
    from semantify.mapping.bundle import load_bundle

    final = tiny_bundle(tmp_path / "b")
    before = tree(final)
    root = str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "-c", KILL_BETWEEN_RENAMES, str(final), root], capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 9, out.stderr[-500:]
    assert not final.exists() and list(tmp_path.glob(".b.old-*"))  # the moment the fallback has
    bundle = load_bundle(final)  # any reader puts the old one back
    assert tree(final) == before and bundle.descriptors == ["tall", "wide hips"]
    assert not list(tmp_path.glob(".b.old-*"))


# --------------------------------------------------------------------------------------------
# One run per output folder
# --------------------------------------------------------------------------------------------
def test_overwrite_refuses_a_folder_of_hidden_files_and_keeps_them(tmp_path):
    """Hidden files are a user's: a folder holding only them is not empty."""
    users = tmp_path / "b"
    users.mkdir()
    (users / ".git").mkdir()
    (users / ".git" / "HEAD").write_text("ref: refs/heads/main")
    (users / ".notes").write_text("mine")
    before = tree(users)
    with pytest.raises(InputError, match="not a bundle"):
        save_again(users)
    assert tree(users) == before


def test_overwrite_refuses_a_bundle_holding_a_users_hidden_file(tmp_path):
    final = tiny_bundle(tmp_path / "b")
    (final / ".my-settings").write_text("keep me")
    with pytest.raises(InputError, match="'.my-settings', which semantify did not write"):
        save_again(final)
    assert (final / ".my-settings").read_text() == "keep me"


@pytest.mark.parametrize("planted", ["marker only", "marker and weights", "evaluation subfolder", "link"])
def test_a_marker_copied_into_a_users_folder_does_not_make_it_replaceable(tmp_path, planted):
    """Only the whole set of files semantify writes, each a regular file, proves a bundle."""
    bundle = tiny_bundle(tmp_path / "real")
    users = tmp_path / "users"
    users.mkdir()
    (users / "mapper.json").write_bytes((bundle / "mapper.json").read_bytes())
    if planted == "marker and weights":
        (users / "mapper.safetensors").write_bytes(b"my data")
        (users / "evaluation").write_text("a file where semantify writes a folder")
    elif planted == "evaluation subfolder":
        (users / "mapper.safetensors").write_bytes((bundle / "mapper.safetensors").read_bytes())
        (users / "evaluation").mkdir()
        (users / "evaluation" / "results.csv").write_text("a,b")
    elif planted == "link":
        (users / "data").mkdir()
        (users / "data" / "thesis.txt").write_text("years of work")
        (users / "mapper.safetensors").symlink_to(users / "data" / "thesis.txt")
    before = tree(users)
    with pytest.raises(InputError, match="--overwrite would delete it") as info:
        save_again(users)
    assert "\n" not in str(info.value)
    assert tree(users) == before


def test_reading_a_bundle_never_deletes_a_folder_beside_it(tmp_path):
    """A read-only command leaves every folder beside the bundle alone, even one named like a
    replacement's leftover; a writer removes only a leftover that is wholly semantify's."""
    from semantify.mapping.bundle import load_bundle

    final = tiny_bundle(tmp_path / "b")
    users = [tmp_path / ".b.old-1234", tmp_path / ".b.old-drafts", tmp_path / ".b.tmp-99-mine"]
    for folder in users:
        folder.mkdir()
        (folder / "notes.txt").write_text("mine")
    leftover = tmp_path / ".b.old-4321"
    tiny_bundle(leftover)  # a finished replacement's old copy, wholly semantify's
    result = run_cli("export", str(final), "--out", str(tmp_path / "body.obj"))
    assert result.returncode == 0, result.stderr[-800:]
    load_bundle(final)
    assert all((folder / "notes.txt").read_text() == "mine" for folder in users)
    assert leftover.is_dir()  # a reader deletes nothing at all
    save_again(final)
    assert all((folder / "notes.txt").read_text() == "mine" for folder in users)
    assert not leftover.exists()


def test_a_link_at_the_lock_path_is_refused_and_not_written_through(tmp_path, toy_model):
    from semantify.data.generate import generate_dataset
    from semantify.io.folders import lock_path

    out = tmp_path / "ds"
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    lock_path(out).symlink_to(victim)
    with pytest.raises(InputError, match="lock path .* is a symbolic link") as info:
        generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32)
    assert "\n" not in str(info.value) and victim.read_text() == "precious" and not out.exists()
    lock_path(out).unlink()
    lock_path(out).symlink_to(tmp_path / "elsewhere" / "made.txt")  # dangling
    with pytest.raises(InputError, match="symbolic link"):
        generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32)
    assert not (tmp_path / "elsewhere").exists()


def test_a_fifo_at_the_lock_path_is_refused_without_blocking(tmp_path):
    import os

    from semantify.io.folders import folder_lock, lock_path

    out = tmp_path / "ds"
    os.mkfifo(lock_path(out))
    outcome: list[BaseException | None] = []

    def take() -> None:
        try:
            with folder_lock(out):
                outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the test's thread
            outcome.append(exc)

    worker = threading.Thread(target=take, daemon=True)
    worker.start()
    worker.join(timeout=10)
    assert not worker.is_alive(), "taking the lock blocked on a FIFO"
    assert isinstance(outcome[0], InputError) and "not a regular file" in str(outcome[0])


HOLD_LOCK = """
import sys, time
from semantify.io.folders import folder_lock
with folder_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_run_into_a_folder_names_the_process_writing_it(tmp_path, toy_model):
    from semantify.data.generate import generate_dataset
    from semantify.io.folders import FolderBusyError

    out = tmp_path / "ds"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderBusyError, match=f"being written by process {holder.pid} ") as info:
            generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32)
        assert "\n" not in str(info.value)
        assert not out.exists()  # nothing of the second run was written
    finally:
        holder.kill()
        holder.wait()
    ds = generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32)  # lock of a dead run
    assert ds.complete and ds.num_samples == 4


def test_a_lock_file_left_by_a_dead_process_is_taken_over(tmp_path, toy_model):
    from semantify.data.generate import generate_dataset
    from semantify.io.folders import lock_path

    out = tmp_path / "ds"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock_path(out).write_text(json.dumps({"pid": int(dead.stdout), "host": "here", "since": 0, "command": "x"}))
    assert generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32).complete


def test_generate_keeps_its_temporary_files_from_a_run_in_another_folder(tmp_path, toy_model):
    """The stale-temp clean-up only runs under the folder's lock, on that folder."""
    from semantify.data.generate import generate_dataset

    out = tmp_path / "ds"
    generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32, shard_size=2)
    other = tmp_path / "other"
    other.mkdir()
    (other / ".shard-00000.npz.tmp-1").write_bytes(b"in progress")
    generate_dataset(out, toy_model, samples=4, scorer="measure", renderer=None, size=32, shard_size=2)
    assert (other / ".shard-00000.npz.tmp-1").exists()


# --------------------------------------------------------------------------------------------
# No garbage with exit 0
# --------------------------------------------------------------------------------------------
def test_training_that_diverges_is_an_error_and_writes_no_bundle(toy_dataset, tmp_path):
    out = tmp_path / "bundle"
    result = run_cli("train", str(toy_dataset), "--out", str(out), "--descriptors", "height,hip girth",
                     "--epochs", "2", "--lr", "inf")
    one_line_error(result, "--lr")
    assert not out.exists()
    from semantify.mapping.mapper import train_mapper

    c = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    with pytest.raises(InputError, match="training diverged at epoch 1"):
        train_mapper(c * 1e30, c, hidden=(8,), epochs=3, batch_size=16, lr=1e30)


def test_nan_weights_never_reach_an_obj_or_a_json(tmp_path):
    from safetensors.torch import load_file, save_file

    from semantify.apps.export import write_json, write_mesh
    from semantify.mapping.bundle import load_bundle

    bundle = tiny_bundle(tmp_path / "b")
    state = load_file(str(bundle / "mapper.safetensors"))
    state = {k: v.fill_(float("nan")) if k.endswith("bias") else v for k, v in state.items()}
    save_file(state, str(bundle / "mapper.safetensors"))
    with pytest.raises(BundleError, match="NaN or infinite"):
        load_bundle(bundle)
    result = run_cli("export", str(bundle), "--out", str(tmp_path / "body.obj"))
    one_line_error(result, "NaN or infinite")
    assert not (tmp_path / "body.obj").exists() and not (tmp_path / "body.json").exists()
    with pytest.raises(InputError, match="NaN or infinite vertices"):
        write_mesh(tmp_path / "m.obj", np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="not JSON"):
        write_json(tmp_path / "p.json", {"coefficients": [float("nan")]})
    assert not list(tmp_path.glob("*.obj")) and not list(tmp_path.glob("p.json"))


def test_removing_the_new_folder_copy_leaves_nothing_behind(tmp_path):
    """A failed save (here: NaN weights) leaves neither the bundle nor a temporary folder."""
    from semantify.default_plugins.toy import ToyModel
    from semantify.mapping.bundle import save_bundle
    from semantify.mapping.mapper import train_mapper

    model = ToyModel()
    c = model.spaces["shape"].sampler.sample(np.arange(32), 0)
    result = train_mapper(c[:, :2], c, hidden=(8,), epochs=1, batch_size=16, lr=1e-3)
    for p in result.mapper.network.parameters():
        p.data.fill_(float("inf"))
    with pytest.raises(InputError, match="nothing was written"):
        save_bundle(tmp_path / "b", mapper=result, descriptors=["a", "b"], scores=c[:, :2],
                    model_reference=model.reference(), space="shape", scorer_reference=None)
    assert list(tmp_path.iterdir()) == []
