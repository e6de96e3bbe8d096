"""The README and docs/*.md link only to files and headings that exist (the accuracy log lives in docs/)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def heading_anchors(markdown: str) -> set[str]:
    """GitHub's anchors: lower case, punctuation dropped, spaces to hyphens, repeats numbered -1, -2, ..."""
    anchors: set[str] = set()
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        match = None if in_code else re.match(r"^#{1,6} (.+)$", line)
        if match:
            base = re.sub(r"[^\w\- ]", "", match.group(1).strip().lower()).replace(" ", "-")
            anchor, n = base, 0
            while anchor in anchors:
                n += 1
                anchor = f"{base}-{n}"
            anchors.add(anchor)
    return anchors


def broken_links(document: Path) -> list[str]:
    broken = []
    for link in LINK.findall(document.read_text()):
        if re.match(r"^[a-z]+://", link):
            continue
        path, _, anchor = link.partition("#")
        target = (document.parent / path) if path else document
        if not target.exists():
            broken.append(f"{link}: no such file")
        elif anchor and target.suffix == ".md" and anchor not in heading_anchors(target.read_text()):
            broken.append(f"{link}: no such heading")
    return broken


def test_heading_anchors_follow_github_rules():
    anchors = heading_anchors("# A title\n## The default's recipe\n```\n# not a heading\n```\n## A title\n")
    assert anchors == {"a-title", "the-defaults-recipe", "a-title-1"}


def test_broken_links_are_reported(tmp_path):
    (tmp_path / "other.md").write_text("## Present\n")
    page = tmp_path / "page.md"
    page.write_text("[ok](other.md#present) [gone](missing.md) [bad](other.md#absent) [web](https://x.org/a)\n")
    assert broken_links(page) == ["missing.md: no such file", "other.md#absent: no such heading"]


def test_readme_and_docs_links_resolve():
    documents = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "model" / "assets" / "README.md"]
    broken = {str(doc.relative_to(ROOT)): broken_links(doc) for doc in documents}
    assert {doc: links for doc, links in broken.items() if links} == {}
