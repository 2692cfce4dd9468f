"""The docs cannot rot: their commands parse, their paths and links exist, their figures match their sources.

Every shell command in the docs' code blocks goes through its command's own parser
(``hmer_data.cli_docs.parse_command``: nothing runs); paths that name another command's output
(``DIR/round-k``, ``DIR/step-N``) must follow the layout that command writes; docs/cli.md must
equal the commands' ``--help``; every figure in the README's results table must be in the summary
of docs/results.md, and every summary figure of an evaluation must equal its ``metrics.json``.
"""

from __future__ import annotations

import importlib
import inspect
import json
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hmer_data import cli_docs
from hmer_data.cli_docs import CommandError, parse_command

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
README = ROOT / "README.md"
BENCHMARKS = ROOT / "BENCHMARKS.md"
# The pages whose shell blocks must parse: README, BENCHMARKS and docs/*.md (not docs/results/**
# or docs/notes/**, which are run outputs and their notes).
PAGES = [README, BENCHMARKS, *sorted(DOCS.glob("*.md"))]
# Everything under docs/ is checked for words about how the work was done.
ALL_PAGES = [README, BENCHMARKS, *sorted(DOCS.rglob("*.md"))]

FOREIGN = {"make", "source", "export", "lerobot-train", "lerobot-eval", "rerun", "git", "ls", "cd", "pip", "apt-get"}
"""Commands that are not the project's: not parsed (``make`` targets are checked against the Makefile)."""
FOREIGN_MODULES = {"pytest", "pip", "venv"}
LEARNED_RL = {"hmer", "hrl", "seq-hybrid"}
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(/|$)")
"""A path that starts with an upper-case word (RUN, BC_DIR, FT/...) stands for any path."""
ROUND = re.compile(r"^(?P<run>.+)/round-(?P<k>\d+)(/data)?(/(nav|pick|place))?/?$")
STEP = re.compile(r"^(?P<run>.+)/step-\d{8}(/(nav|pick|place))?/?$")


# ---------------------------------------------------------------------------------------------
# Shell blocks -> commands


@dataclass
class DocCommand:
    page: Path
    line: int
    argv: list[str]

    def __str__(self) -> str:
        page = self.page.relative_to(ROOT) if self.page.is_relative_to(ROOT) else self.page.name
        return f"{page}:{self.line}: {shlex.join(self.argv)}"


@dataclass
class Parsed:
    cmd: DocCommand
    name: str
    cfg: object
    paths: list[str] = field(default_factory=list)


def _substitute(line: str, variables: dict[str, str]) -> str:
    line = re.sub(r"\$\(seq (\d+) (\d+)\)", lambda m: " ".join(str(i) for i in range(int(m[1]), int(m[2]) + 1)), line)
    if "$(" in line:
        raise CommandError(f"command substitution other than $(seq A B) in a command: {line}")
    return re.sub(r"\$\{?([A-Za-z_]\w*)\}?", lambda m: variables.get(m[1], f"/{m[1]}"), line)


def shell_commands(page: Path, text: str | None = None) -> list[DocCommand]:
    """Every command line of the page's bash blocks, continuations joined, comments and assignments removed."""
    text = page.read_text() if text is None else text
    out: list[DocCommand] = []
    for block in re.finditer(r"^```(?:bash|sh|shell)\n(.*?)^```", text, re.M | re.S):
        first_line = text[: block.start(1)].count("\n") + 1
        variables: dict[str, str] = {}
        logical: list[tuple[int, str]] = []
        pending, start = "", None
        for i, raw in enumerate(block[1].splitlines()):
            start = i if start is None else start
            if raw.rstrip().endswith("\\"):
                pending += raw.rstrip()[:-1] + " "
                continue
            logical.append((first_line + start, pending + raw))
            pending, start = "", None
        for lineno, line in logical:
            assignment = re.fullmatch(r"\s*([A-Za-z_]\w*)=(\$\(.*\)|\S+)\s*(#.*)?", line)
            if assignment:  # D=$(ls -d reports/demo/*/ | tail -1): a placeholder path for $D
                variables[assignment[1]] = f"/{assignment[1]}" if assignment[2].startswith("$(") else assignment[2]
                continue
            tokens = shlex.split(_substitute(line, variables), comments=True)
            argv: list[str] = []
            for tok in [*tokens, ";"]:
                if tok in ("&&", "||", ";", "|"):
                    while argv and re.fullmatch(r"[A-Za-z_]\w*=.*", argv[0]):  # MUJOCO_GL=egl cmd ...
                        argv.pop(0)
                    if argv:
                        out.append(DocCommand(page, lineno, argv))
                    argv = []
                else:
                    argv.append(tok)
    return out


def _is_python(prog: str) -> bool:
    return re.fullmatch(r"python(3(\.\d+)?)?", Path(prog).name) is not None


def project_or_foreign(cmd: DocCommand) -> bool:
    """True for a project command (to parse); False for a foreign one that checks out; CommandError otherwise."""
    prog = Path(cmd.argv[0]).name
    if _is_python(cmd.argv[0]):
        rest = cmd.argv[1:]
        if rest and rest[0] == "-m":
            return not (len(rest) > 1 and rest[1] in FOREIGN_MODULES)
        if rest and rest[0].endswith(".py"):
            if not (ROOT / rest[0]).is_file():
                raise CommandError(f"{cmd}: no such script {rest[0]}")
            return False
        raise CommandError(f"{cmd}: a python command that runs neither a module nor a script")
    if prog == "make":
        targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.M))
        missing = [t for t in cmd.argv[1:] if not t.startswith("-") and "=" not in t and t not in targets]
        if missing:
            raise CommandError(f"{cmd}: no make target {missing}")
        return False
    return prog not in FOREIGN


def _strings(value: object) -> list[str]:
    """Every string or path in a parsed config, nested configs included."""
    if isinstance(value, str | Path):
        return [str(value)]
    if isinstance(value, dict):
        return [s for k, v in value.items() for s in (*_strings(k), *_strings(v))]
    if isinstance(value, list | tuple):
        return [s for v in value for s in _strings(v)]
    if hasattr(value, "__dataclass_fields__"):
        return [s for f in value.__dataclass_fields__ for s in _strings(getattr(value, f))]
    return []


def parse_page(page: Path, text: str | None = None) -> list[Parsed]:
    """Parse every project command of a page and check the output layouts its paths name."""
    parsed = []
    for cmd in shell_commands(page, text):
        if project_or_foreign(cmd):
            command, cfg = parse_command(cmd.argv)
            parsed.append(Parsed(cmd, command.name, cfg, _strings(cfg)))
    outs = {name: {str(p.cfg.out).rstrip("/") for p in parsed if p.name == name} for name in ("hmer-dagger", "hmer-finetune")}
    for p in parsed:
        for s in p.paths:
            check_path(p, s, outs)
        if p.name == "hmer-eval":
            check_eval(p)
    return parsed


def check_path(p: Parsed, s: str, outs: dict[str, set[str]]) -> None:
    for marker, pattern, writer in (("round-", ROUND, "hmer-dagger"), ("step-", STEP, "hmer-finetune")):
        if f"/{marker}" not in s and not s.startswith(marker):
            continue
        m = pattern.match(s)
        if m is None:
            raise CommandError(f"{p.cmd}: {s!r} is not {writer}'s layout (DIR/{marker}N...)")
        run = m["run"].rstrip("/")
        if run not in outs[writer] and not PLACEHOLDER.match(run):
            raise CommandError(f"{p.cmd}: {s!r}: {run!r} is not the --out of any {writer} command on the page")
    if s.startswith("docs/") and not (ROOT / s).exists():
        raise CommandError(f"{p.cmd}: {s} does not exist")


def check_eval(p: Parsed) -> None:
    from hmer_data.eval.methods import AVAILABLE, LEARNED

    for m in p.cfg.method:
        if m not in AVAILABLE:
            raise CommandError(f"{p.cmd}: unknown method {m!r}")
        ckpt = p.cfg.checkpoints_for(m)
        if m in LEARNED and ckpt is None:
            raise CommandError(f"{p.cmd}: method {m} needs --checkpoints")
        if m in LEARNED_RL and not (STEP.match(str(ckpt)) or PLACEHOLDER.match(str(ckpt))):
            raise CommandError(f"{p.cmd}: method {m} runs an hmer-finetune step folder (DIR/step-NNNNNNNN), got {ckpt}")


def _all_commands() -> list[DocCommand]:
    return [c for page in PAGES for c in shell_commands(page)]


def test_the_docs_have_commands_to_check():
    names = {Path(c.argv[0]).name for c in shell_commands(README)}
    assert {"make", "hmer-collect", "hmer-train-bc", "hmer-eval", "hmer-finetune"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_in_the_docs_parses(page):
    parse_page(page)


BAD = [
    ("hmer-train-bc --dataset RUN --expert nav --include-recovery --out OUT", "Missing value"),
    ("hmer-train-bc --dataset RUN --expert nav --out OUT --no-such-flag 1", "Unrecognized"),
    ("hmer-train-bc --dataset datasets/run1 dagger/round-1/data --expert nav --out OUT", "not the --out"),
    ("hmer-finetune --checkpoints CKPT --tasks full sideways --out OUT", "--tasks must be"),
    ("hmer-eval --method hmer --checkpoints checkpoints/run1 --episodes 200", "step folder"),
    ("hmer-eval --method hbc-ish --checkpoints CKPT", "unknown method"),
    ("hmer-eval --method hmer --checkpoints finetune/run1/step-61440", "layout"),
    ("hmer-frobnicate --out OUT", "not a project command"),
    ("python -m hmer_data.no_such_module", "not a project command"),
    ("python benchmarks/no_such_benchmark.py", "no such script"),
    ("make no-such-target", "no make target"),
    ("hmer-viz docs/results/no-such-run/full --episode 0", "does not exist"),
]


@pytest.mark.parametrize(("command", "message"), BAD, ids=[b[0].split()[0] + ":" + b[1] for b in BAD])
def test_the_checks_reject_bad_commands(command, message, tmp_path):
    page = tmp_path / "page.md"
    with pytest.raises(CommandError, match=re.escape(message)):
        parse_page(page, f"```bash\n{command}\n```\n")


def test_the_checks_accept_a_consistent_page(tmp_path):
    text = """```bash
D=$(ls -d reports/demo/*/ | tail -1)
hmer-dagger --dataset $D/datasets --checkpoints $D/checkpoints --rounds 2 \\
  --out $D/dagger   # a comment
MUJOCO_GL=egl hmer-eval --method hbc --checkpoints $D/dagger/round-2 --episodes 10 --out $D/eval
hmer-collect render --run RUN --episodes $(seq 0 3)
```
"""
    parsed = parse_page(tmp_path / "page.md", text)
    assert [p.name for p in parsed] == ["hmer-dagger", "hmer-eval", "hmer-collect render"]
    assert parsed[2].cfg.episodes == (0, 1, 2, 3)


# ---------------------------------------------------------------------------------------------
# docs/cli.md


def test_cli_reference_matches_the_commands_help():
    text = (DOCS / "cli.md").read_text()
    assert cli_docs.MARKER in text
    assert cli_docs.render_reference(cli_docs.hand_written_part(text)) == text, (
        "docs/cli.md differs from the commands' --help: run `python -m hmer_data.cli_docs`"
    )


def test_every_command_is_in_the_reference_with_the_parser_its_main_uses():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    by_name = cli_docs.BY_NAME
    for script, target in scripts.items():
        assert script in by_name, f"console script {script} is missing from hmer_data.cli_docs.COMMANDS"
        assert by_name[script].main_module == target.split(":")[0]
    for c in cli_docs.COMMANDS:
        main = importlib.import_module(c.main_module).main
        assert c.config in inspect.getsource(main) or c.config in inspect.getsource(inspect.getmodule(main)), c.name
        assert inspect.isclass(cli_docs.config_class(c))


# ---------------------------------------------------------------------------------------------
# Paths and links


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: its text lower-cased, punctuation but ``-`` and ``_`` dropped, spaces as ``-``."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+)$", text, re.M)}


def _links(page: Path) -> list[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.M | re.S)
    return re.findall(r"\]\(([^)\s]+)\)", text)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    for link in _links(page):
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.exists(), f"{page.name}: link to {link}: no such file"
        if anchor and path.suffix == ".md":
            assert anchor in _anchors(path), f"{page.name}: link to {link}: no such heading in {path.name}"


def _named_results_paths(page: Path) -> list[str]:
    """``docs/results/...`` anywhere in the page, and on pages under docs/ also ``results/...`` in code or links."""
    text = page.read_text()
    names = re.findall(r"docs/results/[\w./{},*-]*", text)
    if page.parent == DOCS:
        names += ["docs/" + m for m in re.findall(r"(?<![\w/.])(results/[\w./{},*-]+)", text)]
    return names


def _expand(name: str) -> list[str]:
    m = re.search(r"\{([^{}]*)\}", name)
    if m:
        return [s for alt in m[1].split(",") for s in _expand(name[: m.start()] + alt + name[m.end() :])]
    return [name]


@pytest.mark.parametrize("page", [README, DOCS / "results.md", DOCS / "results-history.md"], ids=lambda p: p.name)
def test_every_results_path_named_exists(page):
    names = _named_results_paths(page)
    assert names
    for name in names:
        for path in _expand(name.rstrip(".,")):
            assert list(ROOT.glob(path)) if "*" in path else (ROOT / path).exists(), f"{page.name} names {path}: no such path"


# ---------------------------------------------------------------------------------------------
# Figures


FIGURE_COLUMNS = ("Success", "Cycle time", "Placement", "Collisions", "Paper")


def _table_after(text: str, heading: str) -> list[dict[str, str]]:
    section = text.split(f"\n{heading}\n", 1)[1].splitlines()
    start = next(i for i, ln in enumerate(section) if ln.startswith("|"))
    block = []
    for ln in section[start:]:
        if not ln.startswith("|"):
            break
        block.append([c.strip() for c in ln.strip().strip("|").split("|")])
    assert len(block) > 2
    header = block[0]
    return [dict(zip(header, row, strict=True)) for row in block[2:]]


def _numbers(cell: str) -> list[float]:
    cell = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", cell)
    cell = re.sub(r"`[^`]*`", "", cell)
    return [float(n.replace(",", "")) for n in re.findall(r"\d[\d,]*(?:\.\d+)?", cell)]


def _folders(cell: str, base: Path) -> set[Path]:
    return {(base / link).resolve() for link in re.findall(r"\]\(([^)]+)\)", cell)}


def readme_rows() -> list[dict[str, str]]:
    return _table_after(README.read_text(), "## Results")


def summary_rows() -> list[dict[str, str]]:
    return _table_after((DOCS / "results.md").read_text(), "## Current summary")


def test_readme_table_has_the_methods():
    methods = " ".join(r["Method"] for r in readme_rows())
    for name in ("Demonstrator", "sequence", "HBC", "Flat-BC", "HMER", "Seq-Hybrid", "HRL", "DAgger"):
        assert name in methods


@pytest.mark.parametrize("row", readme_rows(), ids=lambda r: r["Method"][:40])
def test_every_readme_figure_is_in_the_results_summary_with_its_folder(row):
    folders = _folders(row["Output"], ROOT)
    assert folders, "a README results row without an output folder"
    for f in folders:
        assert f.is_dir() and f.is_relative_to(DOCS / "results"), f
    source = [s for s in summary_rows() if _folders(s["Output"], DOCS) & folders]
    assert source, f"no row of docs/results.md's summary links {sorted(folders)}"
    available = {n for s in source for c in FIGURE_COLUMNS for n in _numbers(s[c])}
    for c in FIGURE_COLUMNS:
        missing = [n for n in _numbers(row[c]) if n not in available]
        assert not missing, f"{c}: {missing} not in docs/results.md's row(s) for these folders"


def _formatted(m: dict) -> tuple[str, str, str, str]:
    def pct(num, den):
        return f"{100 * num / den:.1f}%"

    cycle = m.get("mean_cycle_time_s")
    place = m.get("mean_placement_error_cm")
    return (
        pct(m["successes"], m["episodes"]),
        "" if cycle is None else f"{cycle:.1f} s",
        "" if place is None else f"{place:.1f} cm",
        pct(m["collisions"], m["episodes"]),
    )


@pytest.mark.parametrize("row", summary_rows(), ids=lambda r: r["Method, what ran"][:40])
def test_every_summary_figure_of_an_evaluation_equals_its_metrics(row):
    folders = _folders(row["Output"], DOCS)
    assert folders and all(f.exists() for f in folders), row["Output"]
    if not re.fullmatch(r"\d+\.\d%", row["Success"]):
        return  # sub-task rows: several figures in one cell (their sources are the linked curve.csv / subtasks.json)
    metrics = [f / "metrics.json" for f in folders if (f / "metrics.json").is_file()]
    assert metrics, f"an evaluation row without a folder holding metrics.json: {row['Output']}"
    shown = (row["Success"], row["Cycle time"], row["Placement"], row["Collisions"])
    found = []
    for path in metrics:
        doc = json.loads(path.read_text())
        for m in doc["methods"].values() if "methods" in doc else [doc]:
            found.append(_formatted(m))
    assert shown in found, f"{shown} is none of {found} ({[str(p.relative_to(ROOT)) for p in metrics]})"


# ---------------------------------------------------------------------------------------------
# Size and wording


def test_readme_and_benchmarks_stay_short():
    assert len(README.read_bytes()) <= 10_000
    assert len(BENCHMARKS.read_bytes()) <= 12_000


PROCESS_WORDS = re.compile(r"\bissues?\b|\bthis stop\b|\btracker\b|\bsessions?\b|\bticket\b", re.I)


@pytest.mark.parametrize("page", ALL_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_describe_the_software_not_how_it_was_made(page):
    hits = [ln.strip() for ln in page.read_text().splitlines() if PROCESS_WORDS.search(ln)]
    assert not hits, hits[:3]
