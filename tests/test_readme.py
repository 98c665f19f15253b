"""The README's Python examples run as written (in order, as one session)."""

import re
from pathlib import Path

from nmpc_compare.controllers import dp as dp_module

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2
    monkeypatch.chdir(tmp_path)               # the examples write files (saved value functions)
    namespace = {"__name__": "readme"}
    built = []                                 # the DP builds that run: the reuse must not build
    real_build = dp_module.build_value_function
    monkeypatch.setattr(dp_module, "build_value_function", lambda *a, **k: built.append(1) or real_build(*a, **k))
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    assert len(built) == 1
    out = capsys.readouterr().out
    assert "Decision(input=" in out
    assert (tmp_path / "vf" / "value_function.npz").is_file()
