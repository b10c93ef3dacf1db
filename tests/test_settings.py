"""Generation settings: one object, the same options on every command that generates, read back
from a dataset's manifest so that a dataset can be made again."""

from __future__ import annotations

import pytest

from semantify.errors import InputError

TINY = {"model": "toy", "scorer": "measure", "samples": 6, "size": 32, "views": "front,30:10"}


def cli_app():
    from semantify.cli import _add_commands, app

    if not any(c.name == "generate" for c in app.registered_commands):
        _add_commands()
    return app


def folder_files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_a_datasets_settings_read_back_make_the_same_files_again(tmp_path):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate

    first = generate(tmp_path / "first", **TINY, seed=3, batch_size=4)
    settings = open_dataset(first.path).settings
    assert (settings.model, settings.space, settings.samples, settings.seed, settings.size) == ("toy", "shape", 6, 3, 32)
    assert [v.name for v in settings.view_list()] == ["front", "30:10"]
    again = generate(tmp_path / "again", settings)
    assert folder_files(again.path) == folder_files(first.path)  # the manifest too: nothing differs
    more = generate(tmp_path / "more", settings.replace(samples=9))
    assert more.num_samples == 9 and (more.coefficients[:6] == first.coefficients).all()


def test_generate_and_fit_model_take_the_same_generation_options():
    import typer

    from semantify.data.settings import GenerationSettings

    group = typer.main.get_command(cli_app())

    def options(name):
        params = group.commands[name].params
        return {p.name: (tuple(p.opts), p.help, p.default) for p in params if p.param_type_name == "option"}

    generate, fit = options("generate"), options("fit-model")
    names = [f.name for f, _ in GenerationSettings.flags()]
    assert set(names) | {"gender", "model_option"} <= set(generate)
    for name in names:
        f = GenerationSettings.field_named(name)
        assert generate[name][0][0] == f.metadata["flag"].names[0].split("/")[0]
        if name != "shard":  # fit-model makes the whole dataset
            assert fit[name] == generate[name], name
    assert "shard" not in fit and fit["gender"] == generate["gender"]


def test_a_setting_out_of_range_or_unknown_is_one_line_and_writes_nothing(tmp_path):
    from semantify.data.generate import generate

    for bad, words in (({"size": 8}, "--size must be a whole number from 16"), ({"samples": 0}, "--samples must be a whole number from 1"),
                       ({"shard": (3, 2)}, "shard 3/2"), ({"engine": "spark"}, "--engine 'spark'"),
                       ({"sampels": 4}, "'sampels' is not a generation setting")):
        with pytest.raises(InputError, match=words):
            generate(tmp_path / "ds", **{**TINY, **bad})
    assert not (tmp_path / "ds").exists()


def test_the_command_line_names_a_bad_shard_in_one_line(tmp_path):
    from typer.testing import CliRunner

    result = CliRunner().invoke(cli_app(), ["generate", "-p", "toy", "--scorer", "measure", "--shard", "two",
                                      "--out", str(tmp_path / "ds")])
    assert isinstance(result.exception, InputError) and "--shard 'two': write I/N" in str(result.exception)
    assert not (tmp_path / "ds").exists()
