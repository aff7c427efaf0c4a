"""Sphinx helpers of the lurie-cert documentation.

* ``lurie-cert-toplevel``: a table of every name in ``lurie_cert.__all__``
  with a cross-reference to where it is documented.  With ``nitpicky`` on, a
  public name missing from the API reference is an unresolved reference, so
  the build (``-W``) fails: the reference cannot silently fall behind
  ``__all__``.
* ``lurie-cert-cli``: the ``--help`` of ``lurie-cert`` and of each
  subcommand, taken from :func:`lurie_cert.cli.build_parser` at build time.
* Unqualified references in docstrings (``:class:`InputError```,
  ``:func:`certify_rate```) resolve to the one documented ``lurie_cert``
  object of that name, as Sphinx's own ``.name`` search would; an
  ambiguous or unknown name stays a warning.
* ``docs/design-notes.md §n`` in a docstring becomes a link to section n of
  the design notes (the labels ``s1`` ... ``s8`` there); a section that does
  not exist is an undefined label, which fails the build.
"""

from __future__ import annotations

import os
import re
import types

from docutils import nodes
from docutils.parsers.rst import Directive
from sphinx import addnodes
from sphinx.util.nodes import make_refnode

_NOTES = re.compile(r"docs/design-notes\.md §(\d+)")


class TopLevel(Directive):
    """Table: name in ``lurie_cert.__all__``, and the module documenting it."""

    def run(self):
        import lurie_cert

        table = nodes.table()
        group = nodes.tgroup(cols=2)
        table += group
        group += nodes.colspec(colwidth=1)
        group += nodes.colspec(colwidth=1)
        head = nodes.thead()
        head += _row(nodes.Text("name"), nodes.Text("documented in"))
        group += head
        body = nodes.tbody()
        for name in lurie_cert.__all__:
            obj = getattr(lurie_cert, name)
            if isinstance(obj, types.ModuleType):
                # a lazy name equal to its module's name (certify_network)
                # is shadowed by the submodule once that is imported
                obj = getattr(obj, name)
            # where it is documented: the module the package loads it from
            # (a private module's names are documented where re-exported)
            lazy = getattr(lurie_cert, "_LAZY", {})
            module = f"lurie_cert.{lazy[name]}" if name in lazy else obj.__module__
            kind = "class" if isinstance(obj, type) else "func"
            if isinstance(obj, type) and issubclass(obj, BaseException):
                kind = "exc"
            body += _row(_xref(kind, f"{module}.{name}", f"lurie_cert.{name}"), _xref("mod", module, module))
        group += body
        return [table]


def _xref(kind, target, text):
    """A Python-domain cross-reference that must resolve (nitpicky)."""
    ref = addnodes.pending_xref("", refdomain="py", reftype=kind, reftarget=target,
                                refexplicit=True, refwarn=True)
    ref += nodes.literal(text, text)
    return ref


def _row(*cells):
    row = nodes.row()
    for cell in cells:
        entry = nodes.entry()
        para = nodes.paragraph()
        para += cell
        entry += para
        row += entry
    return row


class CLIHelp(Directive):
    """Literal blocks with ``lurie-cert --help`` and ``lurie-cert COMMAND --help``."""

    def run(self):
        os.environ["COLUMNS"] = "100"  # argparse wraps at the terminal width
        from lurie_cert.cli import build_parser

        parser = build_parser()
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        out = []
        section = nodes.section(ids=["lurie-cert-help"])
        section += nodes.title(text="lurie-cert --help")
        section += nodes.literal_block(text=parser.format_help())
        out.append(section)
        for name, cmd in sub.choices.items():
            section = nodes.section(ids=[f"cli-{name}"], names=[f"cli-{name}"])
            section += nodes.title(text=f"lurie-cert {name}")
            section += nodes.literal_block(text=cmd.format_help())
            self.state.document.note_explicit_target(section)
            out.append(section)
        return out


def _design_notes_links(app, what, name, obj, options, lines):
    """``docs/design-notes.md §n`` -> a reference to label ``sn``."""
    for i, line in enumerate(lines):
        lines[i] = _NOTES.sub(lambda m: f":ref:`docs/design-notes.md §{m.group(1)} <s{m.group(1)}>`", line)


def _unqualified(app, env, node, contnode):
    """Resolve ``InputError`` to the one documented ``lurie_cert....InputError``."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if not target or target.startswith(("lurie_cert.", "_")):
        return None
    domain = env.get_domain("py")
    hits = [(full, obj) for full, obj in domain.objects.items()
            if full.startswith("lurie_cert.") and full.endswith("." + target) and not obj.aliased]
    if len(hits) != 1:
        return None
    full, obj = hits[0]
    return make_refnode(app.builder, node["refdoc"], obj.docname, obj.node_id, contnode, full)


def setup(app):
    app.add_directive("lurie-cert-toplevel", TopLevel)
    app.add_directive("lurie-cert-cli", CLIHelp)
    app.connect("autodoc-process-docstring", _design_notes_links)
    app.connect("missing-reference", _unqualified)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
