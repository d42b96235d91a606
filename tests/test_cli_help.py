"""Every command's --help: a description, examples that parse, help for every option, in
user words (degrees, no reST markup, no internal references)."""

from __future__ import annotations

import argparse
import math
import re
import shlex

import pytest

from relaynav.cli.main import build_parser, main


def all_parsers():
    """(name, parser) of the top-level parser and of every (sub-)command, recursively."""
    out, todo = [], [("relaynav", build_parser())]
    while todo:
        name, parser = todo.pop()
        out.append((name, parser))
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += [(f"{name} {sub}", p) for sub, p in action.choices.items()]
    return sorted(out)


PARSERS = all_parsers()
IDS = [name for name, _ in PARSERS]


def test_every_command_is_there():
    assert {"relaynav demo", "relaynav plan", "relaynav run", "relaynav review", "relaynav match",
            "relaynav build-db", "relaynav query", "relaynav db", "relaynav db info",
            "relaynav db calibrate"} <= set(IDS)


def examples(parser) -> list[str]:
    """The command lines of the epilog's ``examples:`` block (continuations joined,
    comments dropped)."""
    text = (parser.epilog or "").split("examples:", 1)[-1].replace("\\\n", " ")
    return [line.split(" #")[0].strip() for line in text.splitlines() if line.strip().startswith("relaynav ")]


@pytest.mark.parametrize("name, parser", PARSERS, ids=IDS)
def test_description_examples_and_help_of_every_option(name, parser):
    assert parser.description and len(parser.description.split()) >= 8, f"{name}: no description"
    assert parser.formatter_class is argparse.RawDescriptionHelpFormatter  # the layout is kept
    assert "examples:" in (parser.epilog or ""), f"{name}: no examples"
    assert any(ex.startswith(name) for ex in examples(parser)), f"{name}: no example of itself"
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.help == argparse.SUPPRESS:
            continue
        what = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{name}: {what} has no help"


@pytest.mark.parametrize("name, parser", PARSERS, ids=IDS)
def test_examples_parse(name, parser):
    top = build_parser()
    for ex in examples(parser):
        argv = shlex.split(ex)[1:]
        if "--help" in argv:
            with pytest.raises(SystemExit) as exc:
                top.parse_args(argv)
            assert exc.value.code == 0, ex
            continue
        try:
            args = top.parse_args(argv)
        except (SystemExit, argparse.ArgumentError) as exc:
            pytest.fail(f"example of {name} does not parse: {ex} ({exc})")
        assert getattr(args, "func", None) is not None, ex


@pytest.mark.parametrize("name, parser", PARSERS, ids=IDS)
def test_help_speaks_user_words(name, parser):
    text = " ".join(parser.format_help().split())
    for bad in ("``", ":mod:", ":func:", ":class:", "issue ", "spec section", "section 3", "section 6"):
        assert bad not in text, f"{name} --help shows {bad!r}"
    assert "rad/s" not in text.replace("i.e. 0.6 rad/s", ""), f"{name}: angular speeds are in deg/s in the CLI"


def test_w_max_is_in_degrees_per_second(monkeypatch):
    import relaynav.tasks as task
    from relaynav.errors import InputError

    seen = {}

    def fake_run_task(cfg, **kw):
        seen["cfg"] = cfg
        raise InputError("stop here")

    monkeypatch.setattr(task, "run_task", fake_run_task)
    assert main(["run", "--w-max-deg", "30", "--no-log"]) == 2
    assert seen["cfg"].w_max == pytest.approx(math.radians(30))
    assert main(["run", "--no-log"]) == 2  # the default is the library's 0.6 rad/s
    assert seen["cfg"].w_max == pytest.approx(task.TaskConfig().w_max)


@pytest.mark.parametrize("argv", [["--w-max", "0.6"], ["--w-max=0.6"], ["--w-max"]])
def test_old_w_max_is_a_clear_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", *argv, "--no-log"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--w-max-deg" in err and "deg/s" in err
    if "0.6" in " ".join(argv):
        assert re.search(r"--w-max-deg 34\.4 for 0\.6 rad/s", err)
