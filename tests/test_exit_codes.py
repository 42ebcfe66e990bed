"""One exit-code table for every process (agentd.runtime.exit_codes), documented once."""

from __future__ import annotations

import ast

from agentd.runtime.exit_codes import MEANINGS, NOT_RESTARTED, ExitCode, readme_table

from conftest import ROOT


def test_every_code_has_one_meaning_and_the_readme_shows_the_table():
    assert len(ExitCode.__members__) == len(list(ExitCode))          # no aliases
    assert set(MEANINGS) == set(ExitCode)
    assert readme_table() in (ROOT / "README.md").read_text()
    assert ExitCode.START_TIMEOUT in NOT_RESTARTED and ExitCode.RUN_FAILED not in NOT_RESTARTED


def test_no_process_defines_an_exit_code_of_its_own():
    """Every EXIT_* name in agentd/ is bound to an ExitCode member, never to a number."""
    for path in (ROOT / "agentd").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Assign):
                continue
            names = [t for target in node.targets
                     for t in (target.elts if isinstance(target, ast.Tuple) else [target])]
            if not any(isinstance(n, ast.Name) and n.id.startswith("EXIT_") for n in names):
                continue
            values = node.value.elts if isinstance(node.value, ast.Tuple) else [node.value]
            for value in values:
                assert (isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name)
                        and value.value.id == "ExitCode"), (path.name, node.lineno)
