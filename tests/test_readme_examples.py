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
    """A custom move, an optax loop, and the policy (the same code as docs/learning.md's, which
    tests/test_learn.py executes: it trains a policy, too slow to run twice)."""
    blocks = _blocks()
    assert len(blocks) == 3
    learning = (README.parent / "docs" / "learning.md").read_text()
    assert blocks[2] == re.findall(r"```python\n(.*?)```", learning, flags=re.DOTALL)[0]


@pytest.mark.parametrize("index", range(2))
def test_readme_example_runs(index, capsys):
    code = compile(_blocks()[index], f"README example {index + 1}", "exec")
    exec(code, {})  # noqa: S102 -- running the README's own examples is the test
    printed = capsys.readouterr().out.split()
    assert printed and "nan" not in " ".join(printed).lower()
