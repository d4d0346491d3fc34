"""Whether an exercise cell uses the reference implementation: the static scan that the grader
and the notebook's check cells share, so that a ✓ in the notebook means points.

A zero for "calling the reference" is for using it, never for a name the student chose. The scan
flags, in an exercise cell, against the exercise's ``forbidden`` names:

- an import whose module or imported name has a forbidden part: ``import kornia``,
  ``from avatarlib.shape_metrics import iou``, ``from torch.linalg import inv`` (chapter 7 bans
  ``linalg``);
- an attribute of a module, when the attribute is forbidden: ``avatarlib.lbs``,
  ``torch.linalg.inv``, ``F.grid_sample`` after ``import torch.nn.functional as F``;
- a name the cell reads without binding it (a free name of the cell) that an earlier cell
  imported with a forbidden name (``from avatarlib import lbs as blend``, then ``blend(...)``),
  or that is forbidden and was not defined by an earlier cell (``iou`` after
  ``from avatarlib.shape_metrics import *``).

Never a variable, argument, function or class that the cell or an earlier cell defines, nor an
attribute of one (``iou = inter / union``, ``def lookup(...)``, ``self.composite``,
``x.iou``). Python's own scoping decides what is bound where (:mod:`symtable`): a name bound in
one function and read in another is free there; a name read in a nested function and bound at
the cell's level is the cell's. Calls that reach the reference at run time by any other route
(``getattr``, ``importlib``) are seen while the check runs (:func:`course.exercises.watched`).
"""

from __future__ import annotations

import ast
import symtable
from dataclasses import dataclass

from IPython.core.inputtransformer2 import TransformerManager

from course.syntax import parse

_SCOPES = {
    ast.FunctionDef: None,
    ast.AsyncFunctionDef: None,
    ast.ClassDef: None,
    ast.Lambda: "lambda",
    ast.ListComp: "listcomp",
    ast.SetComp: "setcomp",
    ast.DictComp: "dictcomp",
    ast.GeneratorExp: "genexpr",
}  # None: the node's own name


def cell_problem(forbidden, source: str, earlier=()) -> str | None:
    """Why an exercise cell scores zero whatever its function does: a syntax error, or a use of
    the reference (:func:`reference_use`); None when there is nothing."""
    try:
        return reference_use(forbidden, source, earlier)
    except SyntaxError as error:
        return f"syntax error in the exercise cell, line {error.lineno}: {error.msg}"


def reference_use(forbidden, source: str, earlier=()) -> str | None:
    """What in an exercise cell uses the reference, as the message a student is shown, or None.

    forbidden: the exercise's forbidden names; source: the exercise cell; earlier: the sources
    of the cells run before it (for where its free names come from). SyntaxError if the cell
    is not Python.
    """
    code = TransformerManager().transform_cell(source)
    uses = _Scan(set(forbidden), code, _earlier_bindings(earlier)).uses
    if not uses:
        return None
    names = ", ".join(f"`{name}`" for name in sorted({name for _, name in uses}))
    return (
        f"uses {names} in the exercise cell (line {min(uses)[0]}): write it yourself "
        "instead of calling the reference"
    )


def _earlier_bindings(sources) -> dict[str, str | None]:
    """What the earlier cells bound at their top level, the latest binding of each name last:
    the dotted path of an import (``"avatarlib.body.lbs"``), or None for the student's own
    definitions. Cells that are not Python are skipped (the grader reports those itself)."""
    bound = {}
    for source in sources:
        try:
            code = TransformerManager().transform_cell(source)
            table = symtable.symtable(code, "<cell>", "exec")
        except SyntaxError:
            continue
        imports = _imports(parse(code).body)
        bound.update({name: imports.get(name) for name in _cell_bound(table)})
    return bound


def _cell_bound(table: symtable.SymbolTable) -> set[str]:
    """The names a cell binds at its top level, functions' ``global`` assignments included."""
    names = {symbol.get_name() for symbol in table.get_symbols() if symbol.is_local()}
    tables = list(table.get_children())
    while tables:
        child = tables.pop()
        names |= {
            symbol.get_name()
            for symbol in child.get_symbols()
            if symbol.is_declared_global() and symbol.is_assigned()
        }
        tables += child.get_children()
    return names


def _imports(body: list[ast.stmt]) -> dict[str, str]:
    """name -> the dotted path it is bound to, for the imports of one scope (not nested ones)."""
    paths = {}
    for node in _own_nodes(body):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    paths[alias.asname] = alias.name
                else:  # import a.b.c binds a
                    paths[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            module = "." * node.level + (node.module or "")
            paths.update(
                {
                    alias.asname or alias.name: f"{module}.{alias.name}"
                    for alias in node.names
                    if alias.name != "*"
                }
            )
    return paths


def _own_nodes(nodes):
    """The nodes under ``nodes`` that belong to their scope: nested scopes' bodies left out."""
    todo = list(nodes)
    while todo:
        node = todo.pop()
        yield node
        if type(node) in _SCOPES:
            todo += _outer_parts(node)
        else:
            todo += ast.iter_child_nodes(node)


def _outer_parts(node: ast.AST) -> list[ast.AST]:
    """The parts of a scope's node evaluated in the enclosing scope: decorators, defaults,
    annotations, base classes, a comprehension's first iterable."""
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
        args = node.args
        parts = args.defaults + args.kw_defaults
        if not isinstance(node, ast.Lambda):
            parts += (
                node.decorator_list
                + [node.returns]
                + [
                    arg.annotation
                    for arg in args.posonlyargs
                    + args.args
                    + args.kwonlyargs
                    + [args.vararg, args.kwarg]
                    if arg is not None
                ]
            )
        return [part for part in parts if part is not None]
    if isinstance(node, ast.ClassDef):
        return node.decorator_list + node.bases + node.keywords
    return [node.generators[0].iter]


def _inner_parts(node: ast.AST) -> list[ast.AST]:
    """The parts of a scope's node evaluated in its own scope."""
    if isinstance(node, ast.Lambda):
        return [node.body]
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return node.body
    first, *rest = node.generators
    elements = [node.key, node.value] if isinstance(node, ast.DictComp) else [node.elt]
    return [first.target, *first.ifs, *rest, *elements]


@dataclass
class _Scope:
    table: symtable.SymbolTable
    imports: dict[str, str]  # the names this scope's own imports bind
    parent: _Scope | None


class _Scan:
    """The uses of the reference in one cell: ``uses`` holds (line, forbidden name)."""

    def __init__(self, forbidden: set[str], code: str, outer: dict[str, str | None]):
        self.forbidden, self.outer, self.uses = forbidden, outer, set()
        tree, table = parse(code), symtable.symtable(code, "<cell>", "exec")
        self.bound = _cell_bound(table)
        self._visit(tree.body, _Scope(table, _imports(tree.body), None))

    def _origin(self, name: str, scope: _Scope) -> str | None:
        """Where a name read in ``scope`` comes from: a dotted path (an import; the name itself
        when no earlier cell defined it) or None (a definition of the student's)."""
        while scope.parent is not None:
            try:
                symbol = scope.table.lookup(name)
            except KeyError:
                symbol = None
            if symbol is not None and symbol.is_local():
                return scope.imports.get(name)
            if symbol is not None and symbol.is_global():  # declared or implicit
                break
            scope = scope.parent
            while scope.parent is not None and scope.table.get_type() == "class":
                scope = scope.parent  # a function does not see its class's names
        while scope.parent is not None:
            scope = scope.parent
        if name in self.bound:
            return scope.imports.get(name)
        return self.outer.get(name, name)

    def _flag(self, node: ast.AST, parts) -> None:
        self.uses |= {(node.lineno, part) for part in parts if part in self.forbidden}

    def _visit(self, nodes, scope: _Scope) -> None:
        children = {}  # (name, line) -> this scope's child tables in order
        for table in scope.table.get_children():
            children.setdefault((table.get_name(), table.get_lineno()), []).append(table)
        todo = list(nodes)[::-1]
        while todo:
            node = todo.pop()
            if type(node) in _SCOPES:
                todo += _outer_parts(node)[::-1]
                key = (_SCOPES[type(node)] or node.name, node.lineno)
                tables = children.get(key)
                if tables:  # an inlined comprehension (Python 3.12) has no table of its own
                    body = _inner_parts(node)
                    self._visit(body, _Scope(tables.pop(0), _imports(body), scope))
                else:
                    todo += _inner_parts(node)[::-1]
                continue
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                module = node.module if isinstance(node, ast.ImportFrom) else None
                for alias in node.names:
                    self._flag(node, (module or "").split(".") + alias.name.split("."))
                continue
            chain = _chain(node)
            if chain:
                origin = self._origin(chain[0].id, scope)
                if origin is not None:  # a module, or a name imported from one
                    self._flag(node, [origin.split(".")[-1]] + chain[1:])
                continue
            todo += list(ast.iter_child_nodes(node))[::-1]


def _chain(node: ast.AST) -> list | None:
    """``a.b.c`` as [Name a, "b", "c"]; a name as [Name]; None for anything else."""
    attributes = []
    while isinstance(node, ast.Attribute):
        attributes.append(node.attr)
        node = node.value
    return [node] + attributes[::-1] if isinstance(node, ast.Name) else None
