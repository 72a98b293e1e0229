#!/usr/bin/env python3
"""Count import circles between the crate's modules (files), read from the `use` lines and
the `crate::`/`super::`/`self::` paths in src/ (re-exports followed to the defining file).
Prints each strongly connected component of more than one module and the number of
import levels; exits 1 when a circle exists. `#[cfg(test)]` modules are left out: a
kernel's test compares it with the graph-level composition it replaces, which is an
import the other way on purpose.

    python3 scripts/tools/import_cycles.py [SRC_DIR]
"""
import re
import sys
from pathlib import Path

src = Path(sys.argv[1] if len(sys.argv) > 1 else "src")
files = {}
for p in sorted(src.rglob("*.rs")):
    rel = p.relative_to(src).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    files[tuple(parts)] = p

def strip_comments(text):
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return strip_test_modules(text)

def strip_test_modules(text):
    """The text without `#[cfg(test)] mod NAME { ... }` blocks (brace-matched)."""
    out, pos = [], 0
    for m in re.finditer(r"#\[cfg\(test\)\]\s*(?:pub(?:\([^)]*\))?\s+)?mod\s+\w+\s*\{", text):
        if m.start() < pos:
            continue
        depth, i = 1, m.end()
        while i < len(text) and depth:
            depth += {"{": 1, "}": -1}.get(text[i], 0)
            i += 1
        out.append(text[pos:m.start()])
        pos = i
    out.append(text[pos:])
    return "".join(out)

reexports = {}  # (module, item) -> module the item is defined in, from `pub use`

def resolve(path, seen=0):
    """The module a path of names points into: its longest known module prefix, followed
    through that module's `pub use` re-exports, so `crate::io::DisparityMap` counts as an
    import of the file that defines DisparityMap."""
    for n in range(len(path), -1, -1):
        mod = tuple(path[:n])
        if mod in files:
            if n < len(path) and (mod, path[n]) in reexports and seen < 8:
                return resolve(list(reexports[(mod, path[n])]) + path[n + 1:], seen + 1)
            return mod
    return None

def expand_use(tree):
    """Flatten `a::{b, c::{d, e}}` into paths."""
    tree = tree.replace(" ", "").replace("\n", "")
    def rec(prefix, t):
        m = re.match(r"^([^{]*)\{(.*)\}$", t)
        if not m:
            yield prefix + [s for s in t.split("::") if s and s != "self"]
            return
        head = [s for s in m.group(1).split("::") if s]
        depth, cur, items = 0, "", []
        for ch in m.group(2):
            if ch == "," and depth == 0:
                items.append(cur); cur = ""; continue
            depth += ch == "{"; depth -= ch == "}"; cur += ch
        if cur: items.append(cur)
        for it in items:
            yield from rec(prefix + head, it)
    yield from rec([], tree)

def absolute(path, mod, parent):
    """A `use` or expression path as names from the crate root, or None outside the crate."""
    if path[0] == "crate":
        return path[1:]
    if path[0] == "super":
        base = parent[:]
        while path and path[0] == "super":
            base = base[:-1]
            path = path[1:]
        return base + path
    if path[0] == "self":
        return parent + path[1:]
    if tuple(parent + path[:1]) in files:  # a child module named directly
        return parent + path
    return None

def module_paths(mod, p):
    text = strip_comments(p.read_text())
    parent = list(mod)  # `self`, and what `super` climbs from
    uses = []
    for m in re.finditer(r"\b(pub(?:\([^)]*\))?\s+)?use\s+([^;]+);", text):
        for path in expand_use(m.group(2)):
            uses.append((bool(m.group(1)), path))
    exprs = [m.group(0).split("::") for m in re.finditer(r"\b(?:crate|super)(?:::\w+)+", text)]
    return parent, uses, exprs

for mod, p in files.items():
    parent, uses, _ = module_paths(mod, p)
    for public, path in uses:
        target = absolute(path, mod, parent) if path else None
        if public and target:
            reexports[(mod, target[-1])] = target[:-1] if tuple(target) not in files else target

edges = {m: set() for m in files}
for mod, p in files.items():
    parent, uses, exprs = module_paths(mod, p)
    for path in [u for _, u in uses] + exprs:
        if not path:
            continue
        target = absolute(path, mod, parent)
        if target is None:
            continue
        t = resolve(target)
        if t is not None and t != mod and t != ():
            edges[mod].add(t)

# Tarjan's strongly connected components
index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]
sys.setrecursionlimit(10000)
def strong(v):
    index[v] = low[v] = counter[0]; counter[0] += 1; stack.append(v); on.add(v)
    for w in edges[v]:
        if w not in index:
            strong(w); low[v] = min(low[v], low[w])
        elif w in on:
            low[v] = min(low[v], index[w])
    if low[v] == index[v]:
        comp = []
        while True:
            w = stack.pop(); on.discard(w); comp.append(w)
            if w == v: break
        comps.append(comp)
for v in files:
    if v not in index:
        strong(v)
circles = [c for c in comps if len(c) > 1]
name = lambda m: "::".join(m) or "crate"
for c in circles:
    print("circle:", " <-> ".join(sorted(name(m) for m in c)))
# import levels (longest chain) on the condensed graph
comp_of = {m: i for i, c in enumerate(comps) for m in c}
level = {}
for i, c in enumerate(comps):  # Tarjan emits components in reverse topological order
    deps = {comp_of[w] for m in c for w in edges[m]} - {i}
    level[i] = 1 + max((level[d] for d in deps), default=0)
print(f"{len(files)} modules, {len(circles)} import circles, {max(level.values())} import levels")
sys.exit(1 if circles else 0)
