"""Project rules that a unit test can enforce."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from milo_lite import get_preset, seed_everything
from milo_lite.utils import torch_threads

from milo_lite.io import read_json, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("nb", sorted((ROOT / "book").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebooks_are_committed_without_outputs(nb):
    cells = json.loads(nb.read_text())["cells"]
    dirty = [i for i, c in enumerate(cells) if c["cell_type"] == "code" and (c.get("outputs") or c.get("execution_count"))]
    assert not dirty, f"{nb.name}: cells {dirty} have outputs or execution counts; clear them before committing"


def test_every_notebook_is_in_the_toc():
    toc = (ROOT / "_toc.yml").read_text()
    for nb in (ROOT / "book").glob("*.ipynb"):
        assert f"book/{nb.stem}" in toc, f"{nb.name} is not in _toc.yml"


def test_presets(monkeypatch):
    monkeypatch.delenv("MILO_PRESET", raising=False)
    assert get_preset() == "smoke"
    monkeypatch.setenv("MILO_PRESET", "cpu")
    assert get_preset() == "cpu"
    monkeypatch.setenv("MILO_PRESET", "gpu-please")
    with pytest.raises(ValueError, match="unknown preset 'gpu-please'"):
        get_preset()


def test_seed_everything_is_reproducible():
    a = seed_everything(3).random(5)
    b = seed_everything(3).random(5)
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="seed"):
        seed_everything(-1)


def test_write_json_atomic_roundtrip_and_no_partial_file(tmp_path):
    p = write_json_atomic(tmp_path / "r" / "x.json", {"a": np.float64(1.5), "b": np.arange(3)})
    assert read_json(p) == {"a": 1.5, "b": [0, 1, 2]}
    with pytest.raises(TypeError):
        write_json_atomic(tmp_path / "r" / "x.json", {"bad": object()})
    assert read_json(p) == {"a": 1.5, "b": [0, 1, 2]}      # the old file survives a failed write
    assert os.listdir(tmp_path / "r") == ["x.json"]         # and no temporary file is left behind
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_json(tmp_path / "missing.json")


def test_torch_threads_sets_and_restores_the_count():
    import torch
    before = torch.get_num_threads()
    other = before + 1              # differs from the current count, so the check can fail
    with torch_threads(other):
        assert torch.get_num_threads() == other
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(other):   # restored after an error in the block too
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="thread count"), torch_threads(0):
        pass


def _notebook_parts(nb):
    cells = json.loads(nb.read_text())["cells"]
    md = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    figs = {c["metadata"]["mystnb"]["figure"]["name"] for c in cells
            if c["cell_type"] == "code" and "figure" in c.get("metadata", {}).get("mystnb", {})}
    return md, code, figs


@pytest.mark.parametrize("nb", sorted((ROOT / "book").glob("*.ipynb")), ids=lambda p: p.name)
def test_glue_keys_and_figure_references_are_defined(nb):
    """The no-execution book check cannot see glued values or output figures; this test does."""
    import re
    md, code, figs = _notebook_parts(nb)
    # glue("name", ...) and f-string templates such as glue(f"pc_{m}", ...), read as patterns
    patterns = [re.sub(r"\\\{\w+\\\}", r"\\w+", re.escape(k)) for k in re.findall(r'glue\(f?"([^"]+)"', code)]
    for key in re.findall(r"\{glue:text\}`([A-Za-z0-9_]+)", md):
        assert any(re.fullmatch(p, key) for p in patterns), f"{nb.name}: glue key {key!r} is used in the text but never glued"
    for ref in re.findall(r"\{numref\}`([^`]+)`", md):
        assert ref in figs, f"{nb.name}: {{numref}} `{ref}` names no figure of this notebook ({sorted(figs)})"


def test_committed_result_files_carry_their_provenance():
    """Every result file states the command, preset and versions that made it; MuJoCo run files
    also their seed and wall time, and a summary names exactly the seed files beside it."""
    import json

    files = [f for f in (ROOT / "results").rglob("*.json")
             if "scratch" not in f.parts and not f.name.endswith(".partial.json")]   # a run in progress (ignored by git)
    assert files
    for f in files:
        d = json.loads(f.read_text())
        assert d["command"].startswith("python data_scripts/"), f
        assert d["preset"] in ("smoke", "cpu", "paper") and d["versions"].get("torch"), f
        if f.name == "summary.json":
            for m, row in d["methods"].items():
                assert sorted(row["files"]) == sorted(p.name for p in f.parent.glob(f"{m}_seed*.json")), (f, m)
        elif "seed" in d:
            assert isinstance(d["seed"], int) and d["wall_s"] > 0, f


def test_render_check_fails_on_a_page_from_a_failed_build(tmp_path):
    """A tiny book built the way `make book` builds (--keep-going): the page whose cell raised and
    whose figure reference is undefined is flagged, the clean page is not."""
    import subprocess
    import sys

    import nbformat
    sys.path.insert(0, str(ROOT / "tests"))
    from render_check import static_check

    def notebook(cells):
        nb = nbformat.v4.new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "language": "python",
                                                                             "display_name": "Python 3"}})
        return nbformat.writes(nb)
    (tmp_path / "clean.ipynb").write_text(notebook([nbformat.v4.new_markdown_cell("# Clean\n\nText."),
                                                    nbformat.v4.new_code_cell("print(1 + 1)")]))
    (tmp_path / "broken.ipynb").write_text(notebook([
        nbformat.v4.new_markdown_cell("# Broken\n\nSee {numref}`fig-nowhere`."),
        nbformat.v4.new_code_cell("assert 1 == 2, 'a claim that fails'")]))
    (tmp_path / "reader.ipynb").write_text(notebook([
        nbformat.v4.new_markdown_cell("# Reader\n\n| a | b |\n| --- |\n| 1 | 2 |"),   # a malformed table: text
        nbformat.v4.new_code_cell("assert 2 > 1   # a visible check"),
        nbformat.v4.new_code_cell("assert 3 > 1", metadata={"tags": ["hide-input"]}),
        nbformat.v4.new_code_cell("assert 4 > 1", metadata={"tags": ["remove-input"]}),
        nbformat.v4.new_code_cell("rows = ['| x |', '| --- |']\nprint('\\n'.join(rows))")]))   # pipes in code: fine
    (tmp_path / "_toc.yml").write_text("format: jb-book\nroot: clean\nchapters:\n  - file: broken\n  - file: reader\n")
    (tmp_path / "_config.yml").write_text('title: t\nexecute:\n  execute_notebooks: force\n  allow_errors: false\n'
                                          'sphinx:\n  config:\n    numfig: true\n')
    jb = Path(sys.executable).with_name("jupyter-book")
    r = subprocess.run([str(jb), "build", str(tmp_path), "--keep-going"], capture_output=True, text=True, timeout=300)
    html_dir = tmp_path / "_build" / "html"
    assert (html_dir / "broken.html").exists(), r.stdout[-2000:] + r.stderr[-2000:]
    assert static_check(html_dir, ["clean.html", "broken.html", "reader.html"]) == ["broken.html", "reader.html"]
    from render_check import reader_problems
    seen = reader_problems((html_dir / "reader.html").read_text())
    assert len(seen) == 2 and "a table left as text" in seen[0] and seen[1].startswith("1 assert"), seen
    page = (html_dir / "broken.html").read_text()
    from render_check import static_problems
    kinds = " ".join(static_problems(page))
    assert "error output" in kinds and "unresolved reference" in kinds, kinds


def test_a_table_printed_by_a_cell_renders_as_a_table(tmp_path):
    """display(Markdown(pipes)) in a tiny book with the project's output-markdown setting: a <table>."""
    import subprocess
    import sys

    import nbformat
    import yaml
    fmt = yaml.safe_load((ROOT / "_config.yml").read_text())["sphinx"]["config"]["nb_render_markdown_format"]
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_markdown_cell("# Tables"),
        nbformat.v4.new_code_cell('from IPython.display import Markdown, display\n'
                                  'display(Markdown("| task | score |\\n| --- | --- |\\n| Hopper | 0.96 |"))')],
        metadata={"kernelspec": {"name": "python3", "language": "python", "display_name": "Python 3"}})
    (tmp_path / "index.ipynb").write_text(nbformat.writes(nb))
    (tmp_path / "_toc.yml").write_text("format: jb-book\nroot: index\n")
    (tmp_path / "_config.yml").write_text(f"title: t\nexecute:\n  execute_notebooks: force\n"
                                          f"sphinx:\n  config:\n    nb_render_markdown_format: {fmt}\n")
    jb = Path(sys.executable).with_name("jupyter-book")
    r = subprocess.run([str(jb), "build", str(tmp_path)], capture_output=True, text=True, timeout=300)
    page = (tmp_path / "_build" / "html" / "index.html").read_text()
    import re
    assert page.count("<table") == 1 and re.search(r"<td[^>]*>\s*(<p>)?Hopper", page), r.stdout[-1500:]


def test_chapter_times_times_every_code_cell_of_a_chapter(tmp_path):
    import importlib.util
    import json

    import nbformat
    spec = importlib.util.spec_from_file_location("chapter_times", ROOT / "data_scripts" / "chapter_times.py")
    ct = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ct)
    assert ct.chapters()[0] == "book/introduction" and "book/offline_rl" in ct.chapters()
    out = tmp_path / "times.json"
    ct.main(["--only", "introduction", "--out", str(out)])
    r = json.loads(out.read_text())["chapters"]["introduction"]
    nb = nbformat.read(ROOT / "book" / "introduction.ipynb", as_version=4)
    assert r["cells"] == sum(c.cell_type == "code" for c in nb.cells)
    assert 0 < r["slowest_cell_s"] <= r["wall_s"] and r["cells_over_60s"] == []
    with pytest.raises(SystemExit, match="no chapter named"):
        ct.main(["--only", "nope", "--out", str(out)])


def test_the_diagrams_draw_what_their_captions_name():
    from milo_lite.plots import diagrams
    texts = lambda fig: " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    pipe = texts(diagrams.pipeline())
    for word in ("offline data", "expert pairs", "model", "penalty", "rollouts", "cost", "NPG", "policy", "simulator"):
        assert word in pipe, word
    cliff = diagrams.cliff_world(n_good=4)
    assert all(f"$s_{k}$" in texts(cliff) for k in range(1, 5)) and "$B$" in texts(cliff)
    assert "expert action: cost 0" in texts(cliff) and "slip: cost 1" in texts(cliff)


def test_the_readme_names_every_module_of_the_package_in_its_folder():
    """The README's package table (folder | part of the book | modules) lists exactly the modules
    that each folder of milo_lite holds, and the top level's shared helpers."""
    import re
    text = (ROOT / "README.md").read_text()
    table = text.split("### The package", 1)[1].split("\n\n")[2]
    listed = {}
    for row in table.splitlines()[2:]:
        folder, _, modules = [c.strip() for c in row.strip("|").split(" | ", 2)]
        # the module names are the backticked words that open each item of the list
        names = {m.group(1) for m in re.finditer(r"(?:^|, )`([a-z_]+)`", modules)}
        listed["" if folder == "top level" else folder.strip("`/")] = names
    pkg = ROOT / "milo_lite"
    found = {"": {p.stem for p in pkg.glob("*.py") if p.stem != "__init__"}}
    for d in pkg.iterdir():
        if d.is_dir() and (d / "__init__.py").exists():
            found[d.name] = {p.stem for p in d.glob("*.py") if p.stem != "__init__"}
    assert listed == found
