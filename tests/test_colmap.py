"""The casp_hloc.colmap package as a whole: it alone imports pycolmap, its modules import one
way (no cycles, nothing of casp_hloc above ``utils``), and its public names are re-exported.
The per-module tests are in test_colmap_<module>.py (shared data: colmap_synth.py)."""
import ast
from pathlib import Path

import casp_hloc
from casp_hloc import colmap

PACKAGE = Path(casp_hloc.__file__).parent
COLMAP = PACKAGE / "colmap"


def _imports(path: Path) -> list[tuple[str, int]]:
    """(module, level) of every import statement of a file (level: leading dots)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, 0) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.module or "", node.level))
    return out


def _imports_pycolmap(path: Path) -> bool:
    return any(level == 0 and name.split(".")[0] == "pycolmap" for name, level in _imports(path))


def test_only_the_colmap_package_imports_pycolmap():
    # casp_hloc/ only: benchmarks/ (COLMAP's own pipeline as a baseline) and tests/ (reading
    # databases back) may import pycolmap themselves.
    offenders = [str(p.relative_to(PACKAGE)) for p in sorted(PACKAGE.rglob("*.py"))
                 if COLMAP not in p.parents and _imports_pycolmap(p)]
    assert offenders == []
    assert _imports_pycolmap(COLMAP / "database.py")  # the check does see imports
    assert not _imports_pycolmap(COLMAP / "mapping_log.py")  # pure text


def _internal_imports(path: Path) -> tuple[set[str], set[str]]:
    """Sibling modules of casp_hloc.colmap and other casp_hloc modules a module imports."""
    siblings, others = set(), set()
    for name, level in _imports(path):
        if level == 1:
            siblings.add(name.split(".")[0] or "__init__")
        elif level > 1 or name.split(".")[0] == "casp_hloc":
            others.add(name if level == 0 else "casp_hloc." + name)
    return siblings, others


def test_colmap_imports_run_one_way():
    graph = {}
    for p in sorted(COLMAP.glob("*.py")):
        siblings, others = _internal_imports(p)
        graph[p.stem] = siblings
        # utils only (no steps, no pipelines); relative imports two levels up land in casp_hloc
        assert all(o.startswith("casp_hloc.utils") for o in others), (p.name, others)
    del graph["__init__"]
    assert all("__init__" not in deps for deps in graph.values())
    done: set[str] = set()
    while len(done) < len(graph):  # peel modules whose imports are all done: no cycle remains
        ready = {m for m, deps in graph.items() if m not in done and deps <= done}
        assert ready, f"import cycle among {sorted(set(graph) - done)}"
        done |= ready


def test_public_names_are_reexported():
    for name in colmap.__all__:
        assert getattr(colmap, name) is not None
    # every name the package, benchmarks and tests use
    used = ("CAMERA_MODES SfMModel check_version colmap_logging covisibility "
            "create_database_from_model database_stats estimate_absolute_pose import_images "
            "import_keypoints import_matches incremental_mapping make_camera "
            "mapping_failure_reason mapping_log_summary model_stats read_model sift_extractor "
            "triangulate_points verify_matches verify_with_known_poses write_model").split()
    assert set(used) <= set(colmap.__all__)
    from casp_hloc.colmap import SfMModel, read_model  # noqa: F401
