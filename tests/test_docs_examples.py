"""Every ```python block of README.md and docs/*.md runs as written.

Each block runs in a fresh namespace, inside a temporary working directory (files an example writes land
there), with matplotlib on the Agg backend; its figures are closed afterwards. A block that truly cannot
run is skipped only when the line right above its fence (blank lines aside) is a visible marker
``<!-- no-run: reason -->``; the reason is required and there may be at most :data:`MAX_NO_RUN` of them.
``bash`` blocks (shell commands such as ``python -m torchrl_ratslam``) are not run here.
"""

from __future__ import annotations

import dataclasses
import re
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MAX_NO_RUN = 3  # at most a handful of blocks may be marked as not runnable (aim for none)

_OPEN = re.compile(r"^(?P<indent>[ \t]*)```python[ \t]*$")
_CLOSE = re.compile(r"^[ \t]*```[ \t]*$")
_NO_RUN = re.compile(r"^[ \t]*<!--\s*no-run:(?P<reason>.*?)-->[ \t]*$")


@dataclass(frozen=True)
class DocBlock:
    """One ```python block: the file, the 1-based line of its opening fence, its code and the reason
    given by a ``<!-- no-run: reason -->`` marker right above it (None: the block runs)."""

    path: Path
    line: int
    code: str
    no_run: str | None = None

    @property
    def id(self) -> str:
        path = self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path
        return f"{path.as_posix()}:{self.line}"


def collect_blocks(path: Path, text: str | None = None) -> list[DocBlock]:
    """The ```python blocks of one markdown file (``text``: its contents, read from ``path`` if None).

    Example:
        >>> md = "# t\\n\\n<!-- no-run: needs a robot -->\\n```python\\nx = 1\\n```\\n```bash\\nls\\n```\\n"
        >>> [(b.line, b.code, b.no_run) for b in collect_blocks(Path("t.md"), md)]
        [(4, 'x = 1\\n', 'needs a robot')]
    """
    lines = (path.read_text(encoding="utf-8") if text is None else text).splitlines()
    blocks: list[DocBlock] = []
    i = 0
    while i < len(lines):
        m = _OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        start, indent = i, len(m.group("indent"))
        i += 1
        while i < len(lines) and not _CLOSE.match(lines[i]):
            i += 1
        if i == len(lines):
            raise ValueError(f"{path}:{start + 1}: ```python block is never closed")
        code = "".join(line[indent:] + "\n" for line in lines[start + 1 : i])
        j = start - 1
        while j >= 0 and not lines[j].strip():
            j -= 1
        marker = _NO_RUN.match(lines[j]) if j >= 0 else None
        reason = marker.group("reason").strip() if marker else None
        blocks.append(DocBlock(path, start + 1, code, reason))
        i += 1
    return blocks


BLOCKS = [block for path in DOC_FILES for block in collect_blocks(path)]


def test_the_collector_finds_the_blocks():
    """A broken pattern must not pass silently: README.md and docs/*.md hold more than 10 blocks, as many
    as a plain count of their opening fences, and README.md's include the RatSLAM core example."""
    assert len(BLOCKS) > 10
    fences = sum(line.strip() == "```python" for p in DOC_FILES for line in p.read_text().splitlines())
    assert len(BLOCKS) == fences  # an independent count of the opening fences
    readme = [b for b in BLOCKS if b.path.name == "README.md"]
    assert len(readme) >= 4
    assert any("RatSLAM(cfg" in b.code for b in readme) and all(b.line > 1 for b in BLOCKS)
    assert all(b.code.strip() for b in BLOCKS)


def test_collector_on_a_hand_written_file():
    md = "\n".join(
        [
            "text",  # 1
            "```python",  # 2
            "a = 1",  # 3
            "```",  # 4
            "<!-- no-run: talks to a robot -->",  # 5
            "",  # 6
            "```python",  # 7
            "b = 2",  # 8
            "```",  # 9
            "```bash",  # 10
            "python -m torchrl_ratslam",  # 11
            "```",  # 12
            "1. a list item:",  # 13
            "   ```python",  # 14
            "   c = 3",  # 15
            "     d = 4",  # 16
            "   ```",  # 17
        ]
    )
    got = [(b.line, b.code, b.no_run) for b in collect_blocks(Path("x.md"), md)]
    assert got == [(2, "a = 1\n", None), (7, "b = 2\n", "talks to a robot"), (14, "c = 3\n  d = 4\n", None)]
    with pytest.raises(ValueError, match=r"x\.md:1: ```python block is never closed"):
        collect_blocks(Path("x.md"), "```python\nx = 1\n")


def test_no_run_markers_are_few_and_give_a_reason():
    skipped = [b for b in BLOCKS if b.no_run is not None]
    assert len(skipped) <= MAX_NO_RUN, [b.id for b in skipped]
    markers = sum(p.read_text(encoding="utf-8").count("<!-- no-run:") for p in DOC_FILES)
    assert markers == len(skipped), "a no-run marker must stand right above a ```python fence"
    for b in skipped:
        assert b.no_run, f"{b.id}: a no-run marker needs a reason (<!-- no-run: reason -->)"


def run_block(block: DocBlock) -> None:
    """Execute one block in a fresh namespace; line numbers in tracebacks are the markdown file's.
    Raises AssertionError naming the file and line of the block on any exception."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    source = "\n" * block.line + block.code  # the code's first line is the line after the fence
    try:
        exec(compile(source, str(block.path), "exec"), {"__name__": "__main__"})  # as a reader's script
    except Exception as e:
        tb = "".join(traceback.format_exception(e))
        raise AssertionError(f"{block.id}: the example raised {type(e).__name__}: {e}\n{tb}") from e
    finally:
        plt.close("all")


@pytest.mark.parametrize("block", BLOCKS, ids=[b.id for b in BLOCKS])
def test_example_runs(block, tmp_path, monkeypatch):
    if block.no_run is not None:
        pytest.skip(f"{block.id}: marked no-run: {block.no_run}")
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)  # examples that draw random inputs run the same way every time
    failure = None
    try:
        run_block(block)
    except AssertionError as e:
        failure = str(e)
    if failure is not None:  # outside the except clause: the report shows the example's traceback only
        pytest.fail(failure, pytrace=False)


def test_run_block_names_the_file_and_line(tmp_path):
    block = DocBlock(tmp_path / "x.md", 7, "a = 1\nraise KeyError('boom')\n")
    with pytest.raises(AssertionError, match=r"x\.md:7: the example raised KeyError") as info:
        run_block(block)
    assert f'File "{tmp_path / "x.md"}", line 9' in str(info.value)  # fence 7, code lines 8 and 9


def test_shipped_irat_config_equals_the_preset_field_by_field():
    from torchrl_ratslam.ratslam import RatSLAMConfig, example_config_path

    path = example_config_path("irat")
    assert path.name == "config_irataus.txt.in" and path.is_file()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every key of the file is read (ROS-only ones are skipped silently)
        cfg = RatSLAMConfig.from_openratslam_file(path)
    preset = RatSLAMConfig.from_preset("irat")
    for f in dataclasses.fields(RatSLAMConfig):
        got, want = getattr(cfg, f.name), getattr(preset, f.name)
        assert got == want and type(got) is type(want), f"{f.name}: file {got!r}, preset {want!r}"
    # OpenRatSLAM's config_irataus.txt.in, by hand
    assert (cfg.image_crop_y_max, cfg.template_x_size, cfg.template_y_size) == (150, 60, 20)
    assert (cfg.vt_shift_match, cfg.vt_step_match, cfg.vt_match_threshold) == (4, 1, 0.03)
    assert (cfg.pc_dim_xy, cfg.pc_vt_inject_energy, cfg.pc_cell_x_size) == (11, 0.1, 0.015)
    assert (cfg.exp_delta_pc_threshold, cfg.exp_loops, cfg.exp_initial_em_deg) == (2.0, 20, 140.0)


def test_example_config_path_rejects_unknown_names():
    from torchrl_ratslam.ratslam import example_config_path

    with pytest.raises(ValueError, match="name.*'mars'.*irat"):
        example_config_path("mars")
