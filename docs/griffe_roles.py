"""Griffe extension of the documentation build: Sphinx roles in docstrings become cross-references.

The docstrings use the roles of the Python domain (:func:`x`, :class:`x`, :meth:`X.y`, :data:`x`, ...), which
Markdown shows as they are. This rewrites them before rendering: a role naming a public object (a name that
``jaxspectral/__init__.py`` re-exports, or one in the ``__all__`` of ``jaxspectral.shapes`` / ``.datasets`` /
``.plot``) becomes an autorefs link (``[`x`][jaxspectral.x]``), checked by the strict build (a reference to a
page that does not exist fails it); any other role (private helpers, module paths) becomes plain code.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

import griffe

ROOT = Path(__file__).resolve().parents[1]
_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|attr|data|mod|exc|obj|const|type):`([^`]+)`")


def public_targets() -> dict[str, str]:
    """Short and qualified names of the public objects -> their qualified name."""
    out: dict[str, str] = {}
    init = ast.parse((ROOT / "jaxspectral" / "__init__.py").read_text(encoding="utf-8"))
    for node in init.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module and node.module.startswith("_"):
            for a in node.names:
                name = a.asname or a.name
                out[name] = out[f"jaxspectral.{name}"] = f"jaxspectral.{name}"
    for mod in ("shapes", "datasets", "plot"):
        tree = ast.parse((ROOT / "jaxspectral" / f"{mod}.py").read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
                for elt in node.value.elts:
                    q = f"jaxspectral.{mod}.{elt.value}"
                    out[q] = out[f"{mod}.{elt.value}"] = q
        out[f"jaxspectral.{mod}"] = f"jaxspectral.{mod}"
    return out


def rewrite(text: str, targets: dict[str, str], module: str | None = None) -> str:
    """``text`` with its Sphinx roles replaced by autorefs links or code spans.

    Parameters
    ----------
    text : str
        A docstring.
    targets : dict
        :func:`public_targets`.
    module : str, optional
        Public submodule the docstring belongs to (``"plot"``): its short names resolve there first.

    Returns
    -------
    str
    """

    def repl(m: re.Match) -> str:
        raw = m.group(1).strip()
        if "<" in raw and raw.endswith(">"):  # :func:`title <target>`
            title, raw = raw[: raw.index("<")].strip(), raw[raw.index("<") + 1 : -1]
        else:
            title = None
        target = raw.lstrip("~.")
        shown = title or (target.rsplit(".", 1)[-1] if raw.startswith("~") else target)
        candidates = [target]
        if module is not None:
            candidates.insert(0, f"{module}.{target}")
        head, _, _ = target.partition(".")
        candidates.append(head)  # X.method -> the class X
        if target.startswith("jaxspectral."):
            parts = target.split(".")
            candidates += [".".join(parts[:3]), ".".join(parts[:2])]
        for c in candidates:
            if c in targets:
                return f"[`{shown}`][{targets[c]}]"
        return f"`{shown}`"

    return _ROLE.sub(repl, text)


class SphinxRoles(griffe.Extension):
    """Rewrite the Sphinx roles of every docstring griffe loads (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__()
        self.targets = public_targets()

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        """Called by griffe for every object it loads."""
        if obj.docstring is None:
            return
        module = obj.module.name if obj.module.name in ("shapes", "datasets", "plot") else None
        obj.docstring.value = rewrite(obj.docstring.value, self.targets, module)
