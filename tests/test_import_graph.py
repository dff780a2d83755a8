"""The architecture as the imports show it (tests/import_graph.py reads them from the source with `ast`):
no import cycles among the modules of egomono4d, service and jobs; the library (egomono4d) imports no Ray;
`jobs` reaches no `service` module; the commit protocol builds on the formats, never the other way round."""

from __future__ import annotations

import textwrap
from pathlib import Path

from tests.import_graph import ROOT, all_imports, cycles, graph, project_modules, project_target


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


def test_the_graph_reader_sees_cycles_through_functions_and_relative_imports(tmp_path):
    """A hand-made tree: a -> b at module level, b -> a inside a function (relative import), c imports a
    only under TYPE_CHECKING (no edge), d -> e (no cycle)."""
    root = _tree(tmp_path, {
        "egomono4d/__init__.py": "",
        "egomono4d/pkg/__init__.py": "",
        "egomono4d/pkg/a.py": "from egomono4d.pkg import b\n",
        "egomono4d/pkg/b.py": "def f():\n    from .a import thing\n",
        "egomono4d/pkg/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from egomono4d.pkg.d import x\n",
        "egomono4d/pkg/d.py": "import egomono4d.pkg.e\n",
        "egomono4d/pkg/e.py": "import os\n",
        "service/__init__.py": "",
        "jobs/__init__.py": "",
    })
    edges = graph(root)
    assert edges["egomono4d.pkg.a"] == {"egomono4d.pkg.b"}
    assert edges["egomono4d.pkg.b"] == {"egomono4d.pkg.a"}
    assert edges["egomono4d.pkg.c"] == set() and edges["egomono4d.pkg.d"] == {"egomono4d.pkg.e"}
    assert cycles(edges) == [["egomono4d.pkg.a", "egomono4d.pkg.b"]]
    _, imports = all_imports(root)
    assert [(i.source, i.target, i.line) for i in imports if i.in_function] == [("egomono4d.pkg.b", "egomono4d.pkg.a", 2)]


def test_no_import_cycles():
    found = cycles(graph())
    assert not found, "import cycles (each a set of modules that import each other): " + "; ".join(
        " <-> ".join(c) for c in found)


def test_the_library_imports_no_ray():
    """Not at module level, not inside a function: Ray is the service's (`service/`)."""
    modules, imports = all_imports()
    ray = [f"{i.source}:{i.line} {i.comment.strip()}" for i in imports
           if i.source.startswith("egomono4d") and (i.target == "ray" or i.target.startswith("ray."))]
    assert not ray, "the library imports Ray: " + "; ".join(ray)
    by_text = [str(p.relative_to(ROOT)) for name, p in modules.items()
               if name.startswith("egomono4d") and "import_module(\"ray" in p.read_text()]
    assert not by_text, by_text


def test_jobs_and_the_library_reach_no_service_module():
    modules, imports = all_imports()
    up = [f"{i.source}:{i.line} -> {i.target}" for i in imports
          if i.source.split(".")[0] in ("egomono4d", "jobs") and (project_target(i.target, modules) or "").startswith("service")]
    assert not up, "layers point down only (jobs and egomono4d never import service): " + "; ".join(up)


def test_formats_never_import_the_commit_protocol():
    """egomono4d.io (codec, formats, readers) is below egomono4d.commit (which writes through it)."""
    modules, imports = all_imports()
    up = [f"{i.source}:{i.line} -> {i.target}" for i in imports
          if i.source.startswith("egomono4d.io") and (project_target(i.target, modules) or "").startswith("egomono4d.commit")]
    assert not up, up
    assert "egomono4d.commit" in project_modules()


# Where every function-level import of a project module states its reason (an optional dependency or a real
# start-up cost) in a comment on its line; elsewhere this is not yet enforced (docs/architecture.md, "Layers").
REASONED = ("egomono4d.commit", "egomono4d.io.__init__", "egomono4d.io.manifests", "egomono4d.io.shards",
            "egomono4d.io.output_reader", "service.runtime", "service.reconstruct", "service.pseudolabel",
            "service.train", "service.bench")
NOT_YET = ("service.runtime.dry_run", "service.runtime.plan")  # the front door's (issue 20), in flight


def _reasoned(module: str) -> bool:
    name = module + ".__init__" if module in ("egomono4d.io",) else module
    return any(name == p or name.startswith(p + ".") for p in REASONED) and not module.startswith(NOT_YET)


def test_function_level_imports_of_project_modules_say_why():
    modules, imports = all_imports()
    silent = [f"{i.source}:{i.line} {i.comment.strip()}" for i in imports
              if i.in_function and _reasoned(i.source) and project_target(i.target, modules) and "#" not in i.comment]
    assert not silent, "a function-level import of a project module without a one-line reason: " + "; ".join(silent)
