#!/usr/bin/env python3
"""Fails when two modules of one crate depend on each other, directly or in a ring.

A module is a source file (`src/session/hub.rs` is `session::hub`). Module `a` depends on
`b` when `a`'s file names a path into `b` (`crate::b::…`, `super::b::…` or a `use` of it).
Edges between a module and its own ancestors or descendants are ignored (a parent declares
and re-exports its children; a child may use what its parent defines), and so are the test
modules inside a file. Every other ring is a cycle: it makes the two modules one unit that
cannot be understood, tested or moved apart.

Usage: module-cycles.py CRATE_SRC_DIR...   (exit status 1 when a cycle is found)
"""

import re
import sys
from pathlib import Path

IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
PATH_RE = re.compile(rf"\b(crate|super)((?:::{IDENT})+|::\{{)")


def module_of(src: Path, file: Path) -> tuple[str, ...]:
    parts = list(file.relative_to(src).with_suffix("").parts)
    if parts and parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    return tuple(parts)


def strip_tests(text: str) -> str:
    """Drops `#[cfg(test)] mod … { … }` blocks and comments."""
    text = re.sub(r"//[^\n]*", "", text)
    out, i = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", text):
        if m.start() < i:
            continue
        out.append(text[i : m.start()])
        depth, j = 1, m.end()
        while j < len(text) and depth:
            depth += {"{": 1, "}": -1}.get(text[j], 0)
            j += 1
        i = j
    out.append(text[i:])
    return "".join(out)


def references(text: str, here: tuple[str, ...]):
    """Yields the module paths `text` names, as tuples from the crate root (`super` is the
    parent of the file's module, whatever the file's layout)."""
    for m in PATH_RE.finditer(text):
        base = () if m.group(1) == "crate" else here[:-1]
        rest = m.group(2)
        if rest == "::{":
            # crate::{a, b::c}: each first-level item.
            end = text.find("}", m.end())
            for item in text[m.end() : end].split(","):
                names = [n for n in item.strip().split("::") if re.fullmatch(IDENT, n)]
                if names:
                    yield base + tuple(names)
            continue
        yield base + tuple(n for n in rest.split("::") if n)


def main(dirs: list[str]) -> int:
    status = 0
    for src_dir in dirs:
        src = Path(src_dir)
        files = sorted(src.rglob("*.rs"))
        modules = {module_of(src, f): f for f in files}
        graph: dict[tuple[str, ...], set[tuple[str, ...]]] = {m: set() for m in modules}
        for module, file in modules.items():
            text = strip_tests(file.read_text(encoding="utf-8"))
            for path in references(text, module):
                # The longest prefix that is a module of this crate.
                target = next(
                    (path[:n] for n in range(len(path), 0, -1) if path[:n] in modules), None
                )
                if target is None or target == module:
                    continue
                related = target[: len(module)] == module or module[: len(target)] == target
                if not related:
                    graph[module].add(target)
        # Also between the crate's top-level modules (a ring through their submodules).
        top: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
        for module, targets in graph.items():
            top.setdefault(module[:1], set())
            for target in targets:
                if target[:1] != module[:1] and module[:1] and target[:1]:
                    top[module[:1]].add(target[:1])
                    top.setdefault(target[:1], set())
        found = {tuple(c) for c in find_cycles(graph)} | {tuple(c) for c in find_cycles(top)}
        for cycle in sorted(found):
            names = ", ".join("::".join(m) for m in cycle)
            print(f"module cycle in {src}: {names} depend on each other", file=sys.stderr)
            status = 1
    return status


def find_cycles(graph):
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
