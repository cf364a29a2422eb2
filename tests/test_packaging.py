

def _module_imports():
    """{module: set of blochmap modules it imports (anywhere in the file)} from the sources."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    modules = {}
    for package in ("solver", "workers", "service"):
        for path in (root / package).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(("blochmap",) + (parts[:-1] if parts[-1] == "__init__" else parts))
            modules[name] = path
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                # `from package import module` imports the module; anything else the package
                for alias in node.names:
                    submodule = f"{node.module}.{alias.name}"
                    found.add(submodule if submodule in modules else node.module)
            elif isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
        graph[name] = {other for other in found if other in modules and other != name}
    return graph


def test_no_import_cycles_and_dependencies_flow_one_way():
    """No module imports another that (directly or not) imports it back, and service →
    workers → solver: solver imports neither, workers does not import service."""
    graph = _module_imports()
    rank = {"solver": 0, "workers": 1, "service": 2}
    for module, imported in graph.items():
        for other in imported:
            assert rank[other.split(".")[1]] <= rank[module.split(".")[1]], (module, other)
    state = {}

    def visit(module, path):
        state[module] = "open"
        for other in sorted(graph[module]):
            if state.get(other) == "open":
                raise AssertionError("import cycle: " + " → ".join(path + [other]))
            if other not in state:
                visit(other, path + [other])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
