"""The README's "Use it from JAX" examples run as written (each block in a fresh namespace)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    text = README.read_text()
    section = text[text.index("## Use it from JAX") :]
    section = section[: section.index("\n## ", 1)]
    return re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)


def test_the_section_has_its_examples():
    assert len(_blocks()) >= 2


@pytest.mark.parametrize("index", range(len(_blocks())))
def test_readme_example_runs(index, capsys):
    code = compile(_blocks()[index], f"README example {index + 1}", "exec")
    exec(code, {})  # noqa: S102 -- running the README's own examples is the test
    printed = capsys.readouterr().out.split()
    assert printed and "nan" not in " ".join(printed).lower()
