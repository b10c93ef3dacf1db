"""Descriptor presets and user files: good lists load, bad ones fail with a line that says why."""

from __future__ import annotations

import json

import pytest

import semantify
from semantify.errors import DescriptorSetError, UnknownNameError
from semantify.interfaces import DescriptorSet
from semantify.selection.descriptors import parse_descriptor_list, read_descriptor_file


def test_paper_presets_are_registered_with_their_words(fresh_plugins):
    names = semantify.list_descriptor_sets()
    for name in ("smpl-male", "smpl-female", "smpl-neutral", "smplx-male", "smplx-female",
                 "smplx-neutral", "flame-shape", "flame-expression", "smal"):
        assert name in names
    smal = semantify.get_descriptor_set("smal")
    assert smal.descriptors == ("hippo", "donkey", "horse", "cow", "lion", "cat", "dog")
    assert set(smal.chosen) == {"cow", "lion", "cat", "dog"}
    male = semantify.get_descriptor_set("smplx-male")
    assert len(male) == 27 and male.variant == {"gender": "male"}
    assert ("short", "tall") in male.antonyms
    assert set(male.chosen) <= set(male.descriptors)
    expr = semantify.get_descriptor_set("flame-expression")
    assert "open mouth" in expr.descriptors and expr.spaces == ("expression",)


def test_text_file_with_comments_and_blank_lines_works_where_a_preset_name_does(tmp_path, fresh_plugins):
    path = tmp_path / "mine.txt"
    path.write_text("# my words\nfat\n\n  long   legs  # spaces folded\nthin\n")
    ds = semantify.get_descriptor_set(str(path))
    assert ds.name == "mine"
    assert ds.descriptors == ("fat", "long legs", "thin")


def test_duplicate_line_names_both_lines(tmp_path):
    path = tmp_path / "dup.txt"
    path.write_text("fat\nthin\nFat\n")
    with pytest.raises(DescriptorSetError, match=r"dup.txt:3: 'Fat' already appears on line 1"):
        read_descriptor_file(path)


def test_file_with_only_comments_is_an_error(tmp_path):
    path = tmp_path / "empty.txt"
    path.write_text("# nothing\n\n")
    with pytest.raises(DescriptorSetError, match="has no descriptors"):
        read_descriptor_file(path)


def test_missing_file_and_unknown_preset_say_what_to_do(tmp_path, fresh_plugins):
    with pytest.raises(DescriptorSetError, match="does not exist"):
        semantify.get_descriptor_set(str(tmp_path / "nope.txt"))
    with pytest.raises(UnknownNameError, match="available: .*smal.*text file"):
        semantify.get_descriptor_set("smol")


def test_json_file_with_pairs_loads_and_bad_json_is_named(tmp_path):
    good = tmp_path / "words.json"
    good.write_text(json.dumps({"descriptors": ["fat", "thin", "tall"], "antonyms": [["fat", "thin"]]}))
    ds = read_descriptor_file(good)
    assert ds.name == "words" and ds.antonyms == (("fat", "thin"),)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DescriptorSetError, match="not valid JSON"):
        read_descriptor_file(bad)
    blank = tmp_path / "blank.json"
    blank.write_text(json.dumps(["fat", "  ", "thin"]))
    with pytest.raises(DescriptorSetError, match="entry 2 is blank"):
        read_descriptor_file(blank)


def test_descriptor_set_rejects_empty_duplicates_and_stray_pairs():
    with pytest.raises(DescriptorSetError, match="is empty"):
        DescriptorSet("x", ())
    with pytest.raises(DescriptorSetError, match="appears twice"):
        DescriptorSet("x", ("fat", "FAT"))
    with pytest.raises(DescriptorSetError, match="not in the list"):
        DescriptorSet("x", ("fat", "thin"), antonyms=(("fat", "tall"),))
    with pytest.raises(DescriptorSetError, match="exactly once"):
        DescriptorSet("x", ("fat",), templates=("a photo",))


def test_comma_separated_list_from_the_command_line(fresh_plugins):
    ds = parse_descriptor_list("fat, long  legs,thin")
    assert ds.descriptors == ("fat", "long legs", "thin")
    with pytest.raises(DescriptorSetError, match="blank"):
        parse_descriptor_list("fat,,thin")
