"""The README and docs/ cannot name what the code lacks: every `llpl` command and option they name, every
`XConfig.field` setting, every `llpl.module.name` and every file exists, and every relative link reaches
its file and heading (docs/tutorial.md's commands are also run, in test_tutorial.py)."""

import importlib
import pkgutil
import re
from pathlib import Path

import typer

import llpl
from llpl.cli import app

REPO = Path(__file__).resolve().parents[1]


def _docs() -> dict[str, str]:
    return {f.name: f.read_text() for f in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]}


def _named_commands(text: str) -> list[str]:
    """Every `llpl ...` the text names: inline code spans and the lines of its bash blocks."""
    spans = re.findall(r"`(llpl [^`]+)`", text)
    for lang, body in re.findall(r"```(\w+)\n(.*?)```", text, re.S):
        if lang == "bash":
            spans += [
                ln.split("  #")[0].split(" > ")[0] for ln in body.splitlines() if ln.startswith("llpl ")
            ]
    return [" ".join(s.split()) for s in spans]


def _unknown_in(root, line: str) -> str | None:
    """What of `line` the command line does not know (a command or an option), else None. Placeholders,
    arguments and values are prose and pass: only the names are checked."""
    import shlex

    rest = shlex.split(line)[1:]
    cmd = root
    while hasattr(cmd, "commands") and rest and not rest[0].startswith("-"):
        if "|" in rest[0]:  # "import csv|rosbag --repair": each of them
            head = line.split(rest[0])[0]
            return next(filter(None, (_unknown_in(root, f"{head}{c} {' '.join(rest[1:])}")
                                      for c in rest[0].split("|"))), None)  # fmt: skip
        if rest[0] not in cmd.commands:
            return f"command {rest[0]!r}"
        cmd, rest = cmd.commands[rest[0]], rest[1:]
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)} | {"--help"}
    for token in rest:
        if token.startswith("--") and token.split("=")[0] not in known:
            return f"option {token.split('=')[0]!r}"
    return None


def test_every_command_and_option_the_docs_name_exists():
    root = typer.main.get_command(app)
    named = {name: _named_commands(text) for name, text in _docs().items()}
    assert sum(map(len, named.values())) >= 50  # README, tutorial, architecture, results (not vacuous)
    wrong = [(name, line, _unknown_in(root, line)) for name, lines in named.items() for line in lines]
    wrong = [f"{name}: {line}: {what}" for name, line, what in wrong if what]
    assert not wrong, "\n".join(wrong)
    # the check itself sees a wrong name
    assert _unknown_in(root, "llpl evolve --policy p --no-such-flag") == "option '--no-such-flag'"
    assert _unknown_in(root, "llpl policy nosuch store") == "command 'nosuch'"
    assert _unknown_in(root, "llpl import csv|nosuch --repair") == "command 'nosuch'"


def test_every_config_field_the_docs_name_exists():
    classes = {}
    for m in pkgutil.walk_packages(llpl.__path__, "llpl."):
        if m.name.startswith("llpl.cli") or m.name == "llpl.sim.manual":  # pygame's, and no config
            continue
        classes |= {n: o for n, o in vars(importlib.import_module(m.name)).items() if n.endswith("Config")}
    text = "\n".join(_docs().values())
    named = set(re.findall(r"\b([A-Z]\w*Config)\.(\w+)", text))
    assert len(named) >= 15  # not vacuous

    def has(c: str, f: str) -> bool:  # a field (with a default or without) or a method
        return c in classes and (
            hasattr(classes[c], f) or f in getattr(classes[c], "__dataclass_fields__", {})
        )

    wrong = [f"{c}.{f}" for c, f in sorted(named) if not has(c, f)]
    assert not wrong, f"the docs name settings the code does not have: {wrong}"


def test_every_module_path_the_docs_name_resolves():
    text = "\n".join(_docs().values())
    named = sorted(set(re.findall(r"`(llpl(?:\.\w+)+)", text)))
    assert len(named) >= 10  # not vacuous

    def resolves(ref: str) -> bool:  # the longest importable module, then attributes
        parts = ref.split(".")
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:i]))
            except ImportError:
                continue
            for a in parts[i:]:
                if not hasattr(obj, a):
                    return False
                obj = getattr(obj, a)
            return True
        return False

    wrong = [r for r in named if not resolves(r)]
    assert not wrong, f"the docs name modules or objects the code does not have: {wrong}"
    assert not resolves("llpl.learn.no_such_module") and not resolves("llpl.learn.gate.no_such_name")


def test_every_file_of_the_repository_the_docs_name_exists():
    text = "\n".join(_docs().values())
    named = set(re.findall(r"`((?:src/llpl|tests|docs|\.ci)/[\w./-]+\.(?:py|md|toml|json|csv))`", text))
    assert len(named) >= 5  # not vacuous
    wrong = sorted(f for f in named if not (REPO / f).is_file())
    assert not wrong, f"the docs name files the repository does not have: {wrong}"


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, each space a hyphen."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_relative_link_of_the_docs_reaches_its_file_and_heading():
    files = {"README.md": REPO / "README.md"} | {f"docs/{f.name}": f for f in (REPO / "docs").glob("*.md")}
    links = 0
    wrong = []
    for name, f in files.items():
        for target in re.findall(r"\]\(([^)\s]+)\)", f.read_text()):
            if re.match(r"\w+://", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (f.parent / path).resolve() if path else f
            links += 1
            if not dest.is_file():
                wrong.append(f"{name}: {target}: no such file")
            elif anchor and anchor not in {
                _slug(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), re.M)
            }:
                wrong.append(f"{name}: {target}: no such heading")
    assert links >= 5 and not wrong, wrong
    assert (
        _slug("Why the paper's -66.8 % is out of reach here") == "why-the-papers--668--is-out-of-reach-here"
    )
