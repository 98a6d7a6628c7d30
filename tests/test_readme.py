"""The README's test command is the one CI runs; the README stays short; the documentation's links and the
repository paths it names exist."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Set

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_BYTES = 15_000
DOC_FILES = sorted([ROOT / "README.md", ROOT / "checkpoints" / "README.md", *(ROOT / "docs").glob("*.md")])
# backticked repository paths (optionally followed by ": symbol" or "::test") in the documentation
_REPO_PATH = re.compile(r"`((?:nuplan_pidimt|tests|checkpoints|submission|hydra_plugins)/[\w./-]*\w)"
                        r"(?:[:][^`]*)?`")
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _readme_test_command() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Tests", 1)[1]
    block = re.search(r"```bash\n(.*?)\n```", section, re.S)
    assert block, "README's Tests section has no bash block"
    return block.group(1).strip()


def _without_code_blocks(text: str) -> str:
    return re.sub(r"```.*?```", "", text, flags=re.S)


def _anchors(path: Path) -> Set[str]:
    """GitHub's heading anchors of a Markdown file (lower case, punctuation dropped, spaces to hyphens)."""
    seen: Dict[str, int] = {}
    out: Set[str] = set()
    for line in _without_code_blocks(path.read_text()).splitlines():
        match = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not match:
            continue
        slug = re.sub(r"[^\w\- ]", "", match.group(1).lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        out.add(slug if count == 0 else f"{slug}-{count}")
    return out


def test_ci_runs_the_readme_test_command() -> None:
    command = _readme_test_command()
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert command in ci_lines, f"README test command {command!r} is not a line of .ci/run"


def test_readme_is_short() -> None:
    size = len((ROOT / "README.md").read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes (at most {README_MAX_BYTES}: details go to docs/)"


def test_readme_keeps_the_renamed_names_section() -> None:
    assert "Renamed and removed names" in (ROOT / "README.md").read_text()


@pytest.mark.parametrize("doc", DOC_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc: Path) -> None:
    broken: List[str] = []
    for target in _LINK.findall(_without_code_blocks(doc.read_text())):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        if not dest.exists():
            broken.append(f"{target} (no file {dest.relative_to(ROOT) if ROOT in dest.parents else dest})")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target} (no heading #{anchor})")
    assert not broken, f"{doc.relative_to(ROOT)}: broken links: {broken}"


@pytest.mark.parametrize("doc", DOC_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_repository_paths_named_exist(doc: Path) -> None:
    missing = sorted({path for path in _REPO_PATH.findall(doc.read_text())
                      if "*" not in path and not (ROOT / path).exists()})
    assert not missing, f"{doc.relative_to(ROOT)} names paths that are not in the repository: {missing}"
