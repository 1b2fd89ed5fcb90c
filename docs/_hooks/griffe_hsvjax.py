"""Griffe extension for the API reference (mkdocstrings), hsvjax's conventions read statically.

- ``from .x import name as name`` (a redundant alias) marks ``name`` as public: it is how hsvjax's
  ``__init__`` files declare their exports (PEP 484's re-export convention); so does a renamed
  import of the package's own module in an ``__init__`` (``from .x import A as B``).
- The docstrings are written in a Google-style layout with reStructuredText inline markup. Sphinx
  roles (``:func:`name```, ``:class:`~hsvjax.x.Name```, ...) become code spans (the ``~`` form keeps
  the last component, as Sphinx shows it), and a paragraph ending in ``::`` ends in ``:`` (its
  indented block is a Markdown code block as it stands).
- An argument entry naming several parameters (``rtol, atol: tolerances``) becomes one entry per
  parameter with the same description, so each gets its type and default from the signature.

The source files are not changed.
"""

from __future__ import annotations

import ast
import re
from typing import Any

import griffe

_ROLE = re.compile(
    r":(?:py:)?(?:func|class|mod|meth|attr|data|obj|exc|const|term|ref):`(~?)([^`]+)`"
)
_LITERAL_ALONE = re.compile(r"(?m)(?:^|[ \t]+)::$")  # "text ::" or a line "::": dropped
_LITERAL_END = re.compile(r"(?m)(?<=\S)::$")  # "text::" -> "text:"


def _role(m: re.Match) -> str:
    target = m.group(2).strip()
    if m.group(1):
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


_PARAM_SECTION = re.compile(
    r"^(\s*)(?:Args|Arguments|Parameters|Keyword Args|Keyword Arguments|Other Parameters):\s*$"
)
_MULTI_ITEM = re.compile(r"^(\s+)(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)(\s*\([^)]*\))?:(\s.*|)$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def expand_param_lists(text: str) -> str:
    """Split ``a, b: description`` entries of argument sections into one entry per name."""
    lines = text.split("\n")
    out: list[str] = []
    i, section = 0, None  # section: the header's indentation while inside an argument section
    while i < len(lines):
        line = lines[i]
        header = _PARAM_SECTION.match(line)
        if header:
            section = len(header.group(1))
            out.append(line)
            i += 1
            continue
        if section is not None and line.strip() and _indent(line) <= section:
            section = None
        item = _MULTI_ITEM.match(line) if section is not None else None
        if not item:
            out.append(line)
            i += 1
            continue
        indent = len(item.group(1))
        body = [item.group(4)]
        i += 1
        while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) > indent):
            body.append(lines[i])
            i += 1
        while len(body) > 1 and not body[-1].strip():  # a blank line closes the entry
            body.pop()
            i -= 1
        for name in (n.strip() for n in item.group(2).split(",")):
            out.append(f"{item.group(1)}{name}{item.group(3) or ''}:{body[0]}")
            out.extend(body[1:])
    return "\n".join(out)


def rst_to_markdown(text: str) -> str:
    """The docstring ``text`` with Sphinx roles as code spans and ``::`` paragraph ends as ``:``."""
    text = _ROLE.sub(_role, text)
    return _LITERAL_END.sub(":", _LITERAL_ALONE.sub("", text))


class HsvjaxConventions(griffe.Extension):
    def on_alias_instance(
        self, *, node: Any, alias: griffe.Alias, agent: Any, **kwargs: Any
    ) -> None:
        if not isinstance(node, ast.ImportFrom):
            return
        in_init = node.level > 0 and getattr(alias.parent, "is_init_module", False)
        for name in node.names:
            if name.asname != alias.name or name.asname.startswith("_"):
                continue
            if name.asname == name.name or in_init:  # renamed exports of a package's own modules
                alias.public = True

    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = expand_param_lists(rst_to_markdown(obj.docstring.value))
