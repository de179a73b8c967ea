"""The README and docs stand alone: every relative link (and its #anchor) resolves to a
file inside the repository, so a clone with nothing beside it has all its docs."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _anchors(md: Path) -> set[str]:
    text = md.read_text()
    ids = set(re.findall(r'id="([^"]+)"', text))
    heads = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
             for h in re.findall(r"^#+\s+(.*)$", text, re.M)}
    return ids | heads


def broken_links(files) -> list[tuple[str, str, str]]:
    bad = []
    for f in files:
        for m in LINK.finditer(f.read_text()):
            link = m.group(1)
            if re.match(r"^[a-z]+:", link):  # http(s), mailto
                continue
            path, _, anchor = link.partition("#")
            target = (f.parent / path).resolve() if path else f
            if ROOT not in target.parents and target != ROOT:
                bad.append((f.name, link, "outside the repository"))
            elif not target.exists():
                bad.append((f.name, link, "missing"))
            elif anchor and target.suffix == ".md" and anchor not in _anchors(target):
                bad.append((f.name, link, "no such anchor"))
    return bad


def test_every_link_in_readme_and_docs_resolves_inside_the_repository():
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "hpccell").rglob("*.md"))]
    assert len(files) > 5
    assert broken_links(files) == []


def test_the_link_check_sees_a_missing_file_an_anchor_and_a_way_out(tmp_path, monkeypatch):
    md = ROOT / "docs" / "model.md"
    probe = tmp_path / "p.md"
    outside = tmp_path / "elsewhere.md"  # a file that exists, beside the repository
    outside.write_text("# elsewhere\n")
    probe.write_text(f"[a]({md}#no-such-heading) [b]({ROOT}/docs/nothing.md) [c]({outside}) "
                     f"[d]({md}) [e](https://example.org)")
    kinds = sorted(k for _, _, k in broken_links([probe]))
    assert kinds == ["missing", "no such anchor", "outside the repository"]
