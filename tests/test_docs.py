"""The README's and the documentation's runnable snippets run, so the pages cannot drift from the
code (issue 43). A fenced block right after a `<!-- runnable -->` line is one: a bash block's
commands run in order in one scratch folder (long runs cut to a few frames), a Python block runs
in the same folder after them. The docs site itself is built strict by .ci/run."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
FRAMES = 3  # a documented run's frames, here
BLOCK = re.compile(r"<!-- runnable -->\n```(bash|python)\n(.*?)```", re.S)


def snippets(page: Path) -> list[tuple[str, str]]:
    """(language, code) of each runnable block of a page."""
    return [(lang, code) for lang, code in BLOCK.findall(page.read_text())]


def commands(code: str) -> list[str]:
    """A bash block's commands: continuation lines joined, comments dropped."""
    joined = code.replace("\\\n", " ")
    return [ln.split("  #")[0].strip() for ln in joined.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def adapted(cmd: str) -> str:
    """A documented command as the test runs it: this checkout's interpreter and data, a few frames."""
    cmd = cmd.replace(".venv/bin/python", sys.executable).replace("../shared/", f"{SHARED}/")
    if " -m workbench.process " in cmd:
        cmd = re.sub(r"--frames \d+", f"--frames {FRAMES}", cmd) if "--frames" in cmd else cmd + f" --frames {FRAMES}"
    return cmd


def run_snippet(lang: str, code: str, cwd: Path) -> subprocess.CompletedProcess:
    """Runs one snippet; the first failing command's result (or the last one's)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the suite's engine cache (WORKBENCH_CACHE) too: an export per snippet would double its time
    if lang == "python":
        code = code.replace("DatasetOptions(frames=50)", f"DatasetOptions(frames={FRAMES})").replace("../shared/", f"{SHARED}/")
        return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, env=env)
    p = subprocess.CompletedProcess("", 0, "", "")
    for cmd in commands(code):
        p = subprocess.run(adapted(cmd), shell=True, cwd=cwd, capture_output=True, text=True, env=env)
        if p.returncode != 0:
            return p
    return p


PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_runnable_snippet_runs(tmp_path):
    found = [(page, lang, code) for page in PAGES for lang, code in snippets(page)]
    assert len(found) >= 4  # the README's own: the main job and its analysis, a table query, YCB-Video, Python
    for page, lang, code in found:
        if "../shared/" in code and not SHARED.is_dir():
            continue  # the real data is absent here: its snippet cannot run (the others do)
        p = run_snippet(lang, code, tmp_path)
        assert p.returncode == 0, f"{page.name}: {code[:200]}\n{p.stderr[-1500:]}"


def test_a_snippet_with_a_renamed_flag_fails(tmp_path):
    """A copy of the README's main-job block with one of its flags renamed, as a page that drifted
    from the code would have it: the runner says the command failed."""
    page = tmp_path / "README.md"
    page.write_text((ROOT / "README.md").read_text().replace("--odometry ../shared", "--odometry-file ../shared"))
    blocks = [(lang, code) for lang, code in snippets(page) if "--odometry-file" in code]
    assert blocks, "the README's YCB-Video block names --odometry"
    p = run_snippet(*blocks[0], tmp_path)
    assert p.returncode != 0 and "--odometry-file" in p.stderr, p.stderr[-800:]


class _Parsed(Exception):
    pass


@pytest.mark.parametrize("command", ["process", "train", "evaluate", "failures", "compare", "generate", "batch"])
def test_every_command_groups_its_options_with_help_texts_and_examples_that_parse(command, monkeypatch):
    """Each command's parser, caught as it parses: every option it has says what it does and sits in a
    group, and its --help ends with examples it accepts."""
    import argparse
    import importlib

    caught: list[argparse.ArgumentParser] = []
    parse = argparse.ArgumentParser.parse_known_args

    def grab(self, *a, **k):
        if not self.add_help:  # a pre-parser (process's --plugin): not the command's
            return parse(self, *a, **k)
        caught.append(self)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", grab)
    mod = importlib.import_module(f"workbench.{command}" if command != "batch" else "workbench.batch.__main__")
    with pytest.raises(_Parsed):
        mod.main(["x"])
    parser = caught[-1]
    missing = [a.option_strings[0] for a in parser._actions if a.option_strings and not a.help and not isinstance(a, argparse._HelpAction)]
    missing += [a.dest for a in parser._actions if not a.option_strings and not a.help]
    assert not missing, f"{command}: options without a help text: {missing}"
    # grouped: no option left in argparse's catch-all "options" group
    loose = [a.option_strings[0] for a in parser._optionals._group_actions if not isinstance(a, argparse._HelpAction)]
    assert not loose, f"{command}: options in no group of their own: {loose}"
    # an epilog of examples, each of which this parser accepts as written
    examples = [ln.split("   ")[0].strip() for ln in (parser.epilog or "").splitlines() if f"-m workbench.{command} " in ln]
    assert len(examples) >= 2, f"{command}: fewer than two examples in its --help epilog: {parser.epilog!r}"
    for line in examples:
        argv = shlex.split(line.split(f"-m workbench.{command} ", 1)[1])
        _, rest = parse(parser, argv)  # argparse exits (SystemExit) on an example it refuses
        if command == "batch":  # what batch does not know it passes to each video's run
            from workbench.run.cli import build_parser

            _, rest = parse(build_parser(), ["x", *rest])
        assert not rest, f"{command}: its example {line!r} has options it does not know: {rest}"
