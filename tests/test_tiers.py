"""The test tiers of ``tests/conftest.py``: each test gets exactly one, the rule follows paths,
fixtures and the override table, and no table entry names a file, test or fixture that is gone."""

from __future__ import annotations

import importlib.util
import re
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# tests/conftest.py is no importable module under --import-mode=importlib: load its tables
_spec = importlib.util.spec_from_file_location("rnrdp_test_tiers", ROOT / "tests" / "conftest.py")
tiers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tiers)
CONFTEST = (ROOT / "tests" / "conftest.py").read_text()

pytest_plugins = ["pytester"]

# A small tree laid out like tests/: the real conftest decides its tiers.
TREE = {
    "tests/server/conftest.py": """
        import pytest

        @pytest.fixture(scope="session")
        def server():
            return "a stand-in for a real rnrdp-serve"

        @pytest.fixture
        def raw(server):
            return server
    """,
    "tests/server/test_routes.py": """
        import pytest

        def test_through_the_server(raw):  # needs ``server`` only through ``raw``
            assert raw

        @pytest.mark.parametrize("dim", [1, 2])
        def test_spec_syntax(dim):
            assert dim
    """,
    "tests/client/test_wire.py": """
        import pytest

        @pytest.mark.parametrize("server", ["http://a", "zenoh:b"])  # an argument, not the fixture
        def test_scheme(server):
            assert server

        @pytest.mark.integration
        def test_marked_by_hand():
            pass
    """,
    "tests/deploy/test_files.py": "def test_unit_file():\n    pass\n",
    "tests/sim_clients/test_units.py": """
        import pytest

        @pytest.mark.parametrize("n", [1])
        def test_adroit_env_real_dims_and_lengths(n):
            pass

        def test_wilson_and_stats():
            pass
    """,
    "tests/sim_clients/test_e2e.py": "def test_episode():\n    pass\n",
    "tests/rnrdp/test_precision.py": """
        import pytest

        @pytest.mark.parametrize("kind", ["rnrdp", "dp"])
        @pytest.mark.parametrize("compiled", [False, True])
        def test_bf16_actions_pass_the_check_and_are_batch_independent(kind, compiled):
            pass
    """,
}
# A plugin for the inner runs: prints each collected test's tier, after any -m has deselected.
TIERDUMP = """
        import pytest

        @pytest.hookimpl(trylast=True)
        def pytest_collection_modifyitems(items):
            for item in items:
                print("TIER", item.nodeid, *[m.name for m in item.iter_markers() if m.name in TIERS])

        TIERS = ("unit", "integration", "sim", "deploy")
"""
EXPECTED = {
    "tests/server/test_routes.py::test_through_the_server": "integration",
    "tests/server/test_routes.py::test_spec_syntax[1]": "unit",
    "tests/server/test_routes.py::test_spec_syntax[2]": "unit",
    "tests/client/test_wire.py::test_scheme[http://a]": "unit",
    "tests/client/test_wire.py::test_scheme[zenoh:b]": "unit",
    "tests/client/test_wire.py::test_marked_by_hand": "integration",
    "tests/deploy/test_files.py::test_unit_file": "deploy",
    "tests/sim_clients/test_units.py::test_adroit_env_real_dims_and_lengths[1]": "sim",
    "tests/sim_clients/test_units.py::test_wilson_and_stats": "unit",
    "tests/sim_clients/test_e2e.py::test_episode": "sim",
    # one parametrization of a test in the table, the others not
    **{f"tests/rnrdp/test_precision.py::test_bf16_actions_pass_the_check_and_are_batch_independent[{c}-{k}]":
       "integration" if c == "True" else "unit" for c in ("False", "True") for k in ("rnrdp", "dp")},
}


def make_tree(pytester: pytest.Pytester, files: dict[str, str]) -> None:
    pytester.makepyprojecttoml(
        "[tool.pytest.ini_options]\naddopts = '--import-mode=importlib --strict-markers'\nmarkers = [\n"
        + "".join(f'  "{t}: tier",\n' for t in tiers.TIERS) + "]\n"
    )
    for rel, text in {"tests/conftest.py": CONFTEST, "tierdump.py": TIERDUMP, **files}.items():
        p = pytester.path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


def tiers_seen(pytester: pytest.Pytester, *args: str) -> dict[str, list[str]]:
    """``{node id: its tier markers}`` of what a run collects (and keeps, with ``-m``)."""
    r = pytester.runpytest_subprocess("--collect-only", "-q", "-p", "tierdump", *args)
    assert r.ret in (0, 5), r.stdout.str() + r.stderr.str()  # 5: -m kept nothing
    return {line.split()[1]: line.split()[2:] for line in r.stdout.lines if line.startswith("TIER ")}


@pytest.fixture
def pytester(pytester, monkeypatch):
    # the inner runs need none of the installed plugins (schemathesis alone is seconds of import)
    monkeypatch.setenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", "1")
    return pytester


def test_each_test_gets_the_tier_its_path_and_fixtures_give(pytester):
    make_tree(pytester, TREE)
    assert tiers_seen(pytester) == {node: [tier] for node, tier in EXPECTED.items()}
    unit = {node for node, tier in EXPECTED.items() if tier == "unit"}
    assert set(tiers_seen(pytester, "-m", "unit")) == unit  # what scripts/test.sh --fast selects


def test_a_unit_run_does_not_import_files_the_table_gives_to_another_tier(pytester):
    make_tree(pytester, {
        "tests/deploy/test_needs_nginx.py": "import no_such_module_here\n\n\ndef test_x():\n    pass\n",
        "tests/test_plain.py": "def test_y():\n    pass\n",
    })
    assert set(tiers_seen(pytester, "-m", "unit")) == {"tests/test_plain.py::test_y"}
    r = pytester.runpytest_subprocess("--collect-only", "-q", "-m", "deploy")
    assert r.ret != 0 and "no_such_module_here" in r.stdout.str()


def test_a_test_with_two_tiers_stops_the_run(pytester):
    make_tree(pytester, {"tests/test_both.py": """
        import pytest

        @pytest.mark.unit
        @pytest.mark.sim
        def test_both():
            pass
    """})
    r = pytester.runpytest_subprocess("--collect-only", "-q")
    assert r.ret != 0
    assert "tests/test_both.py::test_both (unit, sim)" in r.stderr.str()


def test_every_test_collected_in_this_run_has_one_tier(request):
    # what this run collected (the whole suite under scripts/test.sh), before -m deselected any
    items = request.session.items
    assert items
    for item in items:
        assert len(tiers.tiers_marked(item)) == 1, item.nodeid


def _defines(path: Path, name: str) -> bool:
    return path.is_file() and re.search(rf"^\s*def {re.escape(name)}\(", path.read_text(), re.M) is not None


@pytest.mark.parametrize("entry", sorted(tiers.OVERRIDES))
def test_override_entries_name_existing_tests(entry):
    path, _, test = entry.partition("::")
    test = test.split("[", 1)[0]
    assert (ROOT / path).exists(), f"{entry}: no such file or folder"
    assert not test or _defines(ROOT / path, test), f"{entry}: no such test"
    assert tiers.OVERRIDES[entry] in tiers.TIERS


@pytest.mark.parametrize("fixture", sorted(tiers.SERVER_FIXTURES | tiers.SIM_FIXTURES))
def test_fixture_entries_name_existing_fixtures(fixture):
    where, _, name = fixture.partition("::")
    path = ROOT / where
    assert _defines(path if path.suffix == ".py" else path / "conftest.py", name), f"{fixture}: no such fixture"
    assert "@pytest.fixture" in (path if path.suffix == ".py" else path / "conftest.py").read_text()


def test_the_tiers_are_the_declared_markers(pytestconfig):
    declared = {m.split(":", 1)[0].strip() for m in pytestconfig.getini("markers")}
    assert set(tiers.TIERS) <= declared
