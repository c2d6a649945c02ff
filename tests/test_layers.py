"""The import rule, read off the source with `ast` (no module is imported).

  scripts  ->  envs_mjx, dpp_jax           the lab: studies, benchmarks, probes
  envs_mjx ->  dpp_jax's protocol only     dpp_jax.env, the CPU flags, Appendix A's numerics
  dpp_jax  ->  neither                     the command line reaches envs_mjx's public
                                           registry by name (importlib), nothing else

and no import cycle between two modules of a package (lazy imports inside functions count:
a cycle is a cycle whether it is taken at import time or at call time).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
# What envs_mjx may import of dpp_jax: the environment protocol and small shared utilities.
ENVS_MAY_IMPORT = ("dpp_jax.env", "dpp_jax.xla_flags", "dpp_jax.eaip")
# The names of envs_mjx that the command line may use: its public registry.
CLI_MAY_USE = {"make_env", "registered_envs"}


def module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: pathlib.Path) -> set[str]:
  """Absolute module names `path` imports (``from a.b import c`` gives a.b and a.b.c)."""
  package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
  return imports_in(path.read_text(), package)


def imports_in(source: str, package: str) -> set[str]:
  """`imports_of` for source text of a module in `package` (relative imports resolve there)."""
  tree = ast.parse(source)
  found = set()
  for node in walk_runtime(tree):
    if isinstance(node, ast.Import):
      found.update(alias.name for alias in node.names)
    elif isinstance(node, ast.ImportFrom):
      if node.level:  # relative: resolve against the importing package
        base = package.split(".")
        base = base[:len(base) - node.level + 1]
        module = ".".join(base + ([node.module] if node.module else []))
      else:
        module = node.module
      found.add(module)
      found.update(f"{module}.{alias.name}" for alias in node.names)
  return found


def walk_runtime(tree):
  """`ast.walk` without the bodies of ``if TYPE_CHECKING:`` (imports for type names only,
  never executed)."""
  todo = [tree]
  while todo:
    node = todo.pop()
    yield node
    if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
      todo.extend(node.orelse)
      continue
    todo.extend(ast.iter_child_nodes(node))


def sources(package: str) -> list[pathlib.Path]:
  return sorted((ROOT / package).rglob("*.py"))


def graph(packages=("dpp_jax", "envs_mjx", "scripts")) -> dict[str, set[str]]:
  modules = {module_name(p): p for pkg in packages for p in sources(pkg)}
  edges = {}
  for name, path in modules.items():
    edges[name] = {m for m in imports_of(path) if m in modules and m != name}
  return edges


def outside(found: set[str], prefix: str) -> set[str]:
  return {m for m in found if m == prefix or m.startswith(prefix + ".")}


@pytest.mark.parametrize("path", sources("dpp_jax"), ids=lambda p: module_name(p))
def test_dpp_jax_imports_no_environment_and_no_lab(path):
  found = imports_of(path)
  bad = outside(found, "envs_mjx") | outside(found, "scripts") | outside(found, "mujoco")
  assert not bad, f"{module_name(path)} imports {sorted(bad)}: dpp_jax imports neither envs_mjx nor scripts nor mujoco"


def test_the_command_line_reaches_only_the_registry():
  """dpp_jax.cli imports envs_mjx by name at run time and uses only `CLI_MAY_USE` of it."""
  tree = ast.parse((ROOT / "dpp_jax" / "cli.py").read_text())
  names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
  assert "envs_mjx" in names or any(isinstance(n, ast.Constant) and n.value == "envs_mjx" for n in ast.walk(tree))
  used = {n.attr for n in ast.walk(tree)
          if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "envs_mjx"}
  assert used <= CLI_MAY_USE, f"dpp_jax.cli uses envs_mjx.{sorted(used - CLI_MAY_USE)}"
  for path in sources("dpp_jax"):
    if path.name != "cli.py":
      assert '"envs_mjx"' not in path.read_text(), f"{module_name(path)} names envs_mjx"


@pytest.mark.parametrize("path", sources("envs_mjx"), ids=lambda p: module_name(p))
def test_envs_mjx_imports_only_the_protocol(path):
  found = imports_of(path)
  of_library = {m for m in outside(found, "dpp_jax") if m != "dpp_jax"}
  bad = {m for m in of_library if not m.startswith(ENVS_MAY_IMPORT)} | outside(found, "scripts")
  if "dpp_jax" in found:
    bad.add("dpp_jax")
  assert not bad, f"{module_name(path)} imports {sorted(bad)}; envs_mjx may import only {ENVS_MAY_IMPORT}"


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
  """Every strongly connected component of more than one module (Tarjan)."""
  index, low, stack, on, out = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in sorted(edges.get(v, ())):
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        out.append(sorted(comp))

  for v in sorted(edges):
    if v not in index:
      visit(v)
  return out


def package_edges(edges):
  """Edges between modules, ignoring those into a package's own __init__ (which re-exports)."""
  inits = {m for m in edges if (ROOT / m.replace(".", "/") / "__init__.py").exists()}
  return {m: {t for t in targets if t not in inits} for m, targets in edges.items() if m not in inits}


def test_no_import_cycles():
  found = cycles(package_edges(graph()))
  assert not found, f"import cycles: {found}"


def test_the_checker_sees_a_back_edge():
  """The rule can fail: an environment module that imports the trainer (absolutely or
  relatively) is caught, and a two-module cycle is found."""
  for source, package in (("from dpp_jax.train import make_train\n", "envs_mjx"),
                          ("def f():\n  from ..train import make_train\n", "dpp_jax.learners"),
                          ("if TYPE_CHECKING:\n  import os\nelse:\n  import dpp_jax.train\n", "envs_mjx")):
    found = imports_in(source, package)
    assert "dpp_jax.train" in found
    assert {m for m in outside(found, "dpp_jax") if not m.startswith(ENVS_MAY_IMPORT)}
  assert imports_in("if TYPE_CHECKING:\n  from dpp_jax.train import Trainer\n", "envs_mjx") == set()
  assert cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
  assert cycles({"a": {"b"}, "b": set()}) == []
