"""The package's import graph, read from the source (AST over every .py under smplgpu/,
and kernels/ as smplgpu.kernels; function-local imports included, relative imports
resolved): no import cycle, no import against the layer order, and no module importing
another module's _private name. Each failure names the file and line of the import."""
import ast
import os

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir)
# Lowest first; a module may import its own layer and the ones before it.
LAYERS = [("core",), ("reference",), ("backends", "kernels"), ("engine", "render"), ("formats",),
          ("fitting", "training", "synth"), ("jobs",), ("benchmark", "cli")]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}
# The package's face: they import from every layer to re-export it, and nothing imports them.
FACE = {"smplgpu", "smplgpu.__main__", "smplgpu.old_paths"}
# The one exception to the order: kernels sit with backends, and the Warp samplers
# implement synth's specification modules, so they read their constants from them.
KERNEL_SPECS = {"smplgpu.synth.sampling", "smplgpu.synth.counter_rng"}


def _modules() -> dict:
    """{dotted module name: path} of the package and its kernels."""
    out = {}
    for top, package in (("smplgpu", "smplgpu"), ("kernels", "smplgpu.kernels")):
        for folder, dirs, files in os.walk(os.path.join(ROOT, top)):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            rel = os.path.relpath(folder, os.path.join(ROOT, top))
            prefix = package if rel == "." else f"{package}.{rel.replace(os.sep, '.')}"
            for name in sorted(files):
                if name.endswith(".py"):
                    stem = name[:-3]
                    out[prefix if stem == "__init__" else f"{prefix}.{stem}"] = os.path.join(folder, name)
    return out


MODULES = _modules()


def _is_package(module: str) -> bool:
    return MODULES[module].endswith("__init__.py")


def _imports(module: str):
    """(line, imported module, imported names) for each import in `module`'s source,
    anywhere in it; names are those of `from X import a, b` (() for `import X`)."""
    path = MODULES[module]
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), path)
    package = module if _is_package(module) else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            names = tuple(alias.name for alias in node.names)
            yield node.lineno, target, names


def _edges():
    """(module, line, imported module, names taken from it) for imports within the package;
    `from pkg import sub` counts as an import of the module pkg.sub."""
    for module in MODULES:
        for line, target, names in _imports(module):
            if not (target == "smplgpu" or target.startswith("smplgpu.")):
                continue
            submodules = [n for n in names if f"{target}.{n}" in MODULES]
            for name in submodules:
                yield module, line, f"{target}.{name}", ()
            if not submodules or len(submodules) < len(names) or not names:
                yield module, line, target, tuple(n for n in names if n not in submodules)


EDGES = list(_edges())


def _where(module: str, line: int) -> str:
    return f"{os.path.relpath(MODULES[module], ROOT)}:{line}"


def _layer(module: str):
    """The layer name of a module: its subpackage or top-level module under smplgpu."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_module_has_a_layer():
    unplaced = [m for m in MODULES if m not in FACE and _layer(m) not in RANK]
    assert unplaced == [], "add these to LAYERS: " + ", ".join(unplaced)


def test_no_import_goes_up_the_layers():
    upward = []
    for module, line, target, _ in EDGES:
        if module in FACE or target in FACE or target not in MODULES:
            continue
        if _layer(module) == "kernels" and target in KERNEL_SPECS:
            continue
        if RANK.get(_layer(target), -1) > RANK.get(_layer(module), -1):
            upward.append(f"{_where(module, line)}: {module} ({_layer(module)}) imports {target} "
                          f"({_layer(target)})")
    assert upward == [], "imports against the layer order " + " -> ".join(
        "/".join(names) for names in LAYERS) + ":\n" + "\n".join(upward)


def test_no_module_imports_another_modules_private_name():
    private = [f"{_where(module, line)}: {module} imports {target}.{name}"
               for module, line, target, names in EDGES for name in names
               if name.startswith("_") and not name.startswith("__") and target != module]
    private += [f"{_where(module, line)}: {module} imports the private module {target}"
                for module, line, target, _ in EDGES
                if any(p.startswith("_") and not p.startswith("__") for p in target.split("."))]
    assert private == [], "\n".join(private)


def _cycles(graph: dict) -> list:
    """Strongly connected components of more than one module, or a module importing itself
    (Tarjan's algorithm, iterative)."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1 or node in graph.get(node, ()):
                    found.append(sorted(component))
    return found


def test_no_import_cycle():
    graph = {m: set() for m in MODULES if m not in FACE}
    for module, _, target, _ in EDGES:
        if module in graph and target in graph and target != module:
            graph[module].add(target)
    lines = []
    for component in _cycles(graph):
        members = set(component)
        lines.append("cycle: " + ", ".join(component))
        lines += [f"  {_where(module, line)}: {module} imports {target}"
                  for module, line, target, _ in EDGES if module in members and target in members
                  and target != module]
    assert lines == [], "\n".join(lines)

