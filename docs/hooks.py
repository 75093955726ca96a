"""MkDocs hooks of the documentation site (``mkdocs.yml``: ``hooks:``).

- the notebooks of ``notebooks/`` become pages where they are (executed by mkdocs-jupyter in that folder, in quick
  mode unless ``JAXSPECTRAL_NB_QUICK`` is set otherwise), so nothing is copied into ``docs/``; those of the folder
  ``JAXSPECTRAL_DOCS_EXECUTED`` names, if set, were executed already and render as they are, in their place;
- ``cli.md`` is generated from the argument parser of the ``jaxspectral`` command
  (:func:`jaxspectral._cli.build_parser`);
- ``benchmarks.md`` is ``benchmarks/RESULTS.md``, each section's ratio table drawn as a bar chart;
- every public name (those ``jaxspectral/__init__.py`` re-exports, and the ``__all__`` of ``jaxspectral.shapes``,
  ``jaxspectral.datasets`` and ``jaxspectral.plot``) must have an entry in ``docs/api/`` and a docstring: a
  missing one is a warning, which the strict build turns into an error.
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import re
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.jaxspectral")

ROOT = Path(__file__).resolve().parents[1]
SUBMODULES = ("shapes", "datasets", "plot", "nn")
#: methods of the JAX pytree protocol: public for JAX, not for users
PROTOCOL_METHODS = {"tree_flatten", "tree_unflatten"}
#: public constants whose module has no docstring for them yet, described on their API page instead
#: (jaxspectral/_eigsh.py is being edited elsewhere; its docstring belongs there)
DESCRIBED_ON_PAGE: set[str] = set()  # public names documented in page text instead of a docstring


# -- configuration ---------------------------------------------------------------------------------------------------


def on_config(config):
    # notebooks execute on small settings (as tests/test_notebooks.py runs them); JAXSPECTRAL_NB_QUICK=0 for the
    # full ones. One BLAS thread: the build runs beside the test suite on small machines.
    # JAXSPECTRAL_DOCS_EXECUTE=a,b executes only notebooks a.ipynb and b.ipynb (the others render without outputs):
    # tests/test_docs.py checks the rendering of one executed notebook, tests/test_notebooks.py executes them all, so
    # the test build does not execute every notebook a second time. `make docs` executes all of them.
    # JAXSPECTRAL_DOCS_EXECUTED=dir: the notebooks in dir (a folder named notebooks) were executed already (by
    # tests/test_docs.py, which asserts their headline figures on the way) and render as they are, in place of those
    # of notebooks/; they are not executed a second time.
    only = os.environ.get("JAXSPECTRAL_DOCS_EXECUTE", "").strip()
    ignore = [f"*/notebooks/{p.name}" for p in _executed_notebooks()]
    if only:
        keep = {name.strip() for name in only.split(",") if name.strip()}
        notebooks = sorted((Path(config["docs_dir"]).parent / "notebooks").glob("*.ipynb"))
        ignore += [f"*/notebooks/{p.name}" for p in notebooks if p.stem not in keep]
    if ignore:
        config["plugins"]["mkdocs-jupyter"].config["execute_ignore"] = sorted(set(ignore))
    os.environ.setdefault("JAXSPECTRAL_NB_QUICK", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    return config


def _executed_notebooks() -> list[Path]:
    """The already executed notebooks of ``JAXSPECTRAL_DOCS_EXECUTED`` (a folder named ``notebooks``), if set."""
    given = os.environ.get("JAXSPECTRAL_DOCS_EXECUTED", "").strip()
    if not given:
        return []
    folder = Path(given)
    if folder.name != "notebooks" or not folder.is_dir():
        raise ValueError(f"JAXSPECTRAL_DOCS_EXECUTED={given!r} must name a folder called 'notebooks' (the notebook "
                         "pages keep their notebooks/<name>/ address)")
    return sorted(folder.glob("*.ipynb"))


# -- generated pages -------------------------------------------------------------------------------------------------


def _cli_markdown() -> str:
    from jaxspectral._cli import build_parser

    parser = build_parser()
    out = io.StringIO()
    out.write("# Command line\n\n")
    out.write("The `jaxspectral` command is installed with the package (`pip install jaxspectral`, or `make demo` "
              "in a checkout). This page is generated from its argument parser, so it lists exactly the options "
              "`jaxspectral COMMAND --help` prints.\n\n")
    out.write(f"```text\n{parser.format_usage().strip()}\n```\n\n{parser.description}\n\n")
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {choice.dest: choice.help for choice in sub._choices_actions}
    out.write("| command | what it does |\n| --- | --- |\n")
    for name in sub.choices:
        out.write(f"| [`{name}`](#{name}) | {helps.get(name, '')} |\n")
    out.write("\n")
    for name, p in sub.choices.items():
        out.write(f"## `{name}` {{#{name}}}\n\n")
        text = p.description or helps.get(name, "")
        if text:
            out.write(f"{text[0].upper()}{text[1:]}.\n\n" if not text.endswith(".") else f"{text}\n\n")
        out.write(f"```text\n{p.format_usage().strip()}\n```\n\n")
        out.write("| argument | default | help |\n| --- | --- | --- |\n")
        for action in p._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if action.option_strings:
                flags = ", ".join(f"`{s}`" for s in action.option_strings)
                if action.nargs != 0:
                    metavar = action.metavar or (
                        "{" + ",".join(map(str, action.choices)) + "}" if action.choices else action.dest.upper())
                    flags += f" `{metavar}`"
            else:
                flags = f"`{action.metavar or action.dest}`"
            default = "" if action.default in (None, False, argparse.SUPPRESS) else f"`{action.default}`"
            help_text = (action.help or "").replace("|", "\\|")
            if action.choices and action.option_strings and "choices" not in help_text:
                help_text = (help_text + "; " if help_text else "") + "one of " + ", ".join(
                    f"`{c}`" for c in action.choices)
            out.write(f"| {flags} | {default} | {help_text} |\n")
        out.write("\n")
    return out.getvalue()


_TABLE_ROW = re.compile(r"^\|.*\|\s*$")


def _ratio_tables(section: str) -> list[tuple[int, int, list[str], list[list[str]]]]:
    """(first line, last line, header, rows) of the tables in ``section`` with a column headed ``ratio...``."""
    lines = section.split("\n")
    found, i = [], 0
    while i < len(lines):
        if _TABLE_ROW.match(lines[i]) and i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|\s*$", lines[i + 1]):
            j = i + 2
            while j < len(lines) and _TABLE_ROW.match(lines[j]):
                j += 1
            cells = [[c.strip() for c in row.strip().strip("|").split("|")] for row in lines[i:j]]
            header, rows = cells[0], cells[2:]
            if any(h.lower().startswith("ratio") for h in header):
                found.append((i, j, header, rows))
            i = j
        else:
            i += 1
    return found


def _number(cell: str) -> float | None:
    m = re.search(r"-?\d+(\.\d+)?", cell.replace("*", ""))
    return float(m.group(0)) if m else None


def _ratio_figure(title: str, header: list[str], rows: list[list[str]]) -> bytes | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    col = next(k for k, h in enumerate(header) if h.lower().startswith("ratio"))
    labels, values = [], []
    for row in rows:
        if col >= len(row):
            continue
        value = _number(row[col])
        if value is None:
            continue
        label_cells = [c.replace("`", "").replace("*", "") for c in row[:col] if _number(c) is None or len(c) < 6]
        labels.append(" / ".join(c for c in label_cells[:2] if c) or row[0])
        values.append(value)
    if not values:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 0.42 * len(values) + 1.1))
    y = range(len(values))[::-1]
    colors = ["#3f51b5" if v <= 1 else "#c62828" for v in values]
    ax.barh(list(y), values, color=colors)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_yticks(list(y), labels, fontsize=8)
    ax.set_xlabel(header[col].replace("`", "").replace("*", ""))
    ax.set_title(title, fontsize=10)
    for yy, v in zip(y, values, strict=True):
        ax.text(v, yy, f" {v:g}", va="center", fontsize=8)
    ax.set_xlim(0, max(max(values) * 1.18, 1.1))
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="svg")
    plt.close(fig)
    return buf.getvalue()


def _benchmarks(config, files: Files) -> str:
    text = (ROOT / "benchmarks" / "RESULTS.md").read_text(encoding="utf-8")
    parts = re.split(r"(?m)^(## .*)$", text)
    out = [parts[0]]
    for heading, body in zip(parts[1::2], parts[2::2], strict=True):
        title = heading[3:].strip()
        slug = re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")
        tables = _ratio_tables(body)
        if tables:
            start, end, header, rows = tables[0]
            svg = _ratio_figure(title, header, rows)
            if svg is not None:
                files.append(File.generated(config, f"benchmarks/{slug}.svg", content=svg))
                lines = body.split("\n")
                caption = (f"![{title}: ratios against the peers](benchmarks/{slug}.svg)\n\n"
                           f"*{header[next(k for k, h in enumerate(header) if h.lower().startswith('ratio'))]}:"
                           " below 1 (blue) is faster than the peer, above 1 (red) slower.*")
                lines[end:end] = ["", caption]
                body = "\n".join(lines)
        out.append(heading + body)
    return "".join(out)


def _map_directions_figure() -> bytes:
    """The conventions page's picture of the two map directions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse, FancyArrowPatch

    fig, ax = plt.subplots(figsize=(6.4, 2.4))
    sides = ((0.15, "mesh 1", "n1 vertices, evecs1 (n1, k1)"), (0.85, "mesh 2", "n2 vertices, evecs2 (n2, k2)"))
    for x, name, n in sides:
        ax.add_patch(Ellipse((x, 0.5), 0.22, 0.55, color="#c5cae9"))
        ax.text(x, 0.53, name, ha="center", va="center", fontsize=11, weight="bold")
        ax.text(x, 0.08, n, ha="center", va="center", fontsize=8)
    ax.add_patch(FancyArrowPatch((0.28, 0.68), (0.72, 0.68), arrowstyle="-|>", mutation_scale=14, color="#3f51b5",
                                 connectionstyle="arc3,rad=-0.25"))
    ax.text(0.5, 0.93, "fmap_12 (k2, k1): coefficients of f on 1 -> of its image on 2", ha="center", fontsize=8.5,
            color="#3f51b5")
    ax.add_patch(FancyArrowPatch((0.72, 0.32), (0.28, 0.32), arrowstyle="-|>", mutation_scale=14, color="#c62828",
                                 connectionstyle="arc3,rad=-0.25"))
    ax.text(0.5, 0.02 + 0.16, "p2p_21 (n2,): p2p_21[y] = vertex of mesh 1 for vertex y of mesh 2", ha="center",
            fontsize=8.5, color="#c62828")
    ax.set(xlim=(0, 1), ylim=(0, 1))
    ax.axis("off")
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


@event_priority(100)  # before mkdocs-jupyter wraps the notebook files
def on_files(files: Files, config) -> Files:
    executed = {p.name: p for p in _executed_notebooks()}
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        root = executed[nb.name].parents[1] if nb.name in executed else ROOT
        files.append(File(f"notebooks/{nb.name}", str(root), config["site_dir"], config["use_directory_urls"]))
    files.append(File.generated(config, "cli.md", content=_cli_markdown()))
    files.append(File.generated(config, "conventions/map-directions.svg", content=_map_directions_figure()))
    files.append(File.generated(config, "benchmarks.md", content=_benchmarks(config, files)))
    return files


# -- API coverage and docstrings -------------------------------------------------------------------------------------


def _public_names() -> list[str]:
    """``jaxspectral.X`` for every name ``jaxspectral/__init__.py`` re-exports, ``jaxspectral.M.X`` for the
    ``__all__`` of the public submodules."""
    import ast

    names = []
    tree = ast.parse((ROOT / "jaxspectral" / "__init__.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            names += [f"jaxspectral.{a.asname or a.name}" for a in node.names if not (a.asname or a.name)[0] == "_"]
    import importlib

    for mod in SUBMODULES:
        names += [f"jaxspectral.{mod}.{n}" for n in importlib.import_module(f"jaxspectral.{mod}").__all__]
    return names


def _documented(docs_dir: Path) -> set[str]:
    found = set()
    for md in (docs_dir / "api").glob("*.md"):
        found |= set(re.findall(r"(?m)^::: (jaxspectral(?:\.\w+)+)\s*$", md.read_text(encoding="utf-8")))
    return found


def on_pre_build(config):
    import griffe

    names = _public_names()
    missing = [n for n in names if n not in _documented(Path(config["docs_dir"]))]
    for n in missing:
        log.warning(f"public name {n} has no API entry in docs/api/*.md (add '::: {n}')")
    package = griffe.load("jaxspectral", search_paths=[str(ROOT)], resolve_aliases=True,
                          resolve_external=False)
    undocumented = []
    for n in names:
        obj = package
        for part in n.split(".")[1:]:
            obj = obj[part]
        target = obj.final_target if obj.is_alias else obj
        if (not target.docstring or not target.docstring.value.strip()) and n not in DESCRIBED_ON_PAGE:
            undocumented.append(f"{n} ({target.filepath.relative_to(ROOT)})")
        if target.is_class:
            for member in target.members.values():
                if (member.name.startswith("_") or member.name in PROTOCOL_METHODS or member.is_alias
                        or not member.is_function):
                    continue
                if not member.docstring:
                    undocumented.append(f"{n}.{member.name} ({target.filepath.relative_to(ROOT)})")
    for n in undocumented:
        log.warning(f"public name {n} has no docstring")
