"""The command-line scripts' exit codes (scripts/cape_cli.py): an operator's user error is exit 1,
an operator's internal error (a bug: its report names the report file) exit 2, as the user
guide and docs/farm.md promise a farm's triage. No bpy: the operators are stand-ins raising
what ``bpy.ops`` raises for an error report."""
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts"))
import cape_cli  # noqa: E402


def _exit(report: str, capsys) -> tuple[int, str]:
    def operator(**_kw):
        raise RuntimeError(f"Error: {report}\n")

    with pytest.raises(SystemExit) as got:
        cape_cli.run_main(lambda args: cape_cli.op(operator) or 0, "bake_anim", [])
    return got.value.code, capsys.readouterr().err


def test_an_operators_user_error_exits_1_and_its_bug_exits_2(capsys):
    code, err = _exit("CAPE Body has no armature object", capsys)
    assert code == 1 and err.strip() == "bake_anim: error: CAPE Body has no armature object"
    line = "CAPE internal error in cape.bake (a bug, not your input): details in /tmp/r/cape-error-1.txt"
    code, err = _exit(line, capsys)
    assert code == 2 and err.strip() == f"bake_anim: error: {line}"
