"""Map files and states are checked for their values, not only their format: bounds declared on the
fields, ids between modules, the image shape; a damaged header is a ``ValueError`` naming the file,
never another exception; the backend a map was made with is the one it continues on."""

from __future__ import annotations

import json
import math
import random
import struct

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from test_slam import CFG, _loop_frames

from torchrl_ratslam.ratslam import RatSLAM
from torchrl_ratslam.ratslam.io import metadata_checksum, read_metadata, tensors_checksum
from torchrl_ratslam.state import BOUND_TOLERANCE, Field, Ref, StateSpec, check_refs

NAN = float("nan")


def _drive(slam: RatSLAM, frames, vo_last: int = 3) -> RatSLAM:
    """Two streams around a loop; stream 1 skips every third frame (fewer templates and experiences, so
    its slots are partly padding) and the last ``vo_last`` frames use visual odometry (its profiles are
    saved)."""
    for i, f in enumerate(frames):
        odo = {} if i >= len(frames) - vo_last else {"vtrans": 1.0, "vrot": 0.5}
        slam.step(torch.stack([f, f.flip(1)]), dt=0.1, active=torch.tensor([True, i % 3 != 1]), **odo)
    return slam


@pytest.fixture(scope="module")
def good() -> dict[str, torch.Tensor]:
    return _drive(RatSLAM(CFG, batch_size=(2,)), _loop_frames(12, seed=7, laps=1.5)).state_dict()


def _target() -> RatSLAM:
    """A RatSLAM that has a state of its own (another loop), which a refused load must keep."""
    return _drive(RatSLAM(CFG, batch_size=(2,)), _loop_frames(12, seed=5, laps=1.0))


def _copy(slam: RatSLAM) -> tuple[dict[str, torch.Tensor], tuple | None]:
    return {k: v.clone() for k, v in slam.state_dict().items()}, slam.image_shape


def _unchanged(slam: RatSLAM, before) -> bool:
    state, shape = before
    now = slam.state_dict()
    return (
        now.keys() == state.keys()
        and all(torch.equal(now[k], state[k]) for k in state)
        and (slam.image_shape == shape)
    )


def _set(key, index, value):
    def edit(s):
        s[key][index] = value

    return edit


def _like(key, index, of, stream):
    """``key[index] = of[stream]``: an id one past the entries a count says exist."""

    def edit(s):
        s[key][index] = s[of][stream]

    return edit


def _one_association_too_few(s):
    s["pose_cells.num_vt"][1] -= 1
    s["pose_cells.current_vt"][1] = 0  # stays a valid id of the pose cells' own table


def _as_float64(s):
    s["local_view.templates"] = s["local_view.templates"].double()


LV, PC, EM = (
    "LocalViewCells.load_state_dict: ",
    "PoseCellNetwork.load_state_dict: ",
    "ExperienceMap.load_state_dict: ",
)
IN_01 = r"expected values in \[0, 1\]"
# (name, edit of a good state, message): base state has 12 / 8 templates, 17 / 10 experiences and links
BAD_VALUES = [
    ("NaN activity", _set("pose_cells.activity", (0, 0, 0, 0), NAN), PC + "'activity' contains non-finite"),
    (
        "negative activity",
        _set("pose_cells.activity", (1, 2, 3, 4), -0.25),
        PC + "'activity' has values down to -0.25: expected values >= 0",
    ),
    ("NaN template", _set("local_view.templates", (0, 0, 0, 0), NAN), LV + "'templates' contains non-finite"),
    (
        "template above 1",
        _set("local_view.templates", (0, 11, 2, 3), 1.5),
        LV + "'templates' has values up to 1.5: " + IN_01,
    ),
    (
        "template below 0",
        _set("local_view.templates", (1, 7, 0, 0), -0.01),
        LV + "'templates' has values down to -0.01: " + IN_01,
    ),
    ("template of another dtype", _as_float64, "'templates' has dtype torch.float64: expected torch.float32"),
    ("negative decay", _set("pose_cells.vt_decay", (0, 0), -1.0), PC + "'vt_decay' has values down to -1"),
    (
        "negative link length",
        _set("experience_map.link_d", (0, 0), -0.1),
        EM + "'link_d' has values down to -0.1: expected values >= 0",
    ),
    (
        "negative link time",
        _set("experience_map.link_dt", (1, 9), -2.0),
        EM + "'link_dt' has values down to -2",
    ),
    ("negative accumulated time", _set("experience_map.accum_time", 1, -1.0), EM + "'accum_time' has values"),
    (
        "infinite map pose",
        _set("experience_map.exp_pose", (0, 3, 1), math.inf),
        EM + "'exp_pose' contains non-",
    ),
    (
        "odometry profile above 1",
        _set("visual_odometry.prev_rot", (0, 5), 2.0),
        "VisualOdometry.load_state_dict: 'prev_rot' has values up to 2: " + IN_01,
    ),
    ("negative template count", _set("local_view.num_templates", 1, -1), LV + "'num_templates' has negative"),
    (
        "template count beyond the stored",
        _set("local_view.num_templates", 0, 13),
        LV + "'num_templates' = 13 exceeds the 12 stored slots of 'T'",
    ),
    (
        "current template outside the store",
        _like("local_view.current_id", 1, "local_view.num_templates", 1),
        LV + "'current_id' refers to entries that do not exist: expected ids below 'num_templates'",
    ),
    (
        "experience of a template that does not exist",
        _set("experience_map.exp_vt", (1, 0), 8),
        r"RatSLAM.load_state_dict: 'experience_map.exp_vt' refers to entries that do not exist: expected ids "
        r"below 'local_view.num_templates' \(stream 1 has 8, 'local_view.num_templates' is 8\)",
    ),
    (
        "previous template that does not exist",
        _set("experience_map.prev_vt", 0, 15),
        r"'experience_map.prev_vt' refers to entries that do not exist.*stream 0 has 15, .* is 12\)",
    ),
    (
        "previous template below -1",
        _set("experience_map.prev_vt", 0, -2),
        EM + "'prev_vt' has values below -1",
    ),
    (
        "one pose-cell association too few",
        _one_association_too_few,
        r"RatSLAM.load_state_dict: 'pose_cells.num_vt' = 7 in stream 1 differs from "
        r"'local_view.num_templates' = 8: expected equal counts",
    ),
    (
        "link to an experience that does not exist",
        _like("experience_map.link_dst", (0, 0), "experience_map.num_exps", 0),
        EM + "'link_dst' refers to entries that do not exist: expected ids below 'num_exps'",
    ),
    (
        "negative link source",
        _set("experience_map.link_src", (1, 2), -1),
        EM + "'link_src' has values below 0",
    ),
    (
        "current experience outside the map",
        _like("experience_map.current", 1, "experience_map.num_exps", 1),
        EM + "'current' refers to entries that do not exist: expected ids below 'num_exps'",
    ),
    (
        "experience count beyond capacity",
        _set("experience_map.num_exps", 0, 18),
        EM + "'num_exps' = 18 exceeds the 17 stored slots of 'N'",
    ),
    (
        "negative experience template",
        _set("experience_map.exp_vt", (0, 0), -1),
        EM + "'exp_vt' has values below",
    ),
    ("negative frame count", _set("slam.frame", 0, -1), "'frame' has values below 0"),
]


@pytest.mark.parametrize("name,edit,message", BAD_VALUES, ids=[c[0] for c in BAD_VALUES])
def test_bad_values_are_refused_by_name_and_change_nothing(good, name, edit, message):
    state = {k: v.clone() for k, v in good.items()}
    edit(state)
    target = _target()
    before = _copy(target)
    with pytest.raises(ValueError, match=message):
        target.load_state_dict(state, image_shape=(16, 64))
    assert _unchanged(target, before)
    target.load_state_dict(
        {k: v.clone() for k, v in good.items()}, image_shape=(16, 64)
    )  # the good one loads
    assert all(torch.equal(target.state_dict()[k], v) for k, v in good.items())


def test_padding_is_not_checked_and_rounding_of_float_images_is_allowed(good):
    """Stream 1 has 8 of the 12 template slots in use: values in slots 8..11 are padding. Float images may
    exceed [0, 1] by 1e-6 (RatSLAM.step's tolerance), so the bounds allow BOUND_TOLERANCE."""
    assert good["local_view.num_templates"].tolist() == [12, 8]
    state = {k: v.clone() for k, v in good.items()}
    state["local_view.templates"][1, 8:] = 7.0  # padding
    state["experience_map.exp_vt"][1, 10:] = 99  # padding: stream 1 has 10 experiences
    state["local_view.templates"][0, 0, 0, 0] = 1.0 + 1e-6
    state["pose_cells.activity"][0, 0, 0, 0] = -BOUND_TOLERANCE / 2
    slam = RatSLAM(CFG, batch_size=(2,))
    slam.load_state_dict(state, image_shape=(16, 64))
    assert float(slam.local_view.templates[1, 8:].max()) == 7.0
    # float images with values up to 1 + 1e-6: the map they make loads back
    made = RatSLAM(CFG)
    for f in _loop_frames(12, seed=2, laps=0.5):
        f = f.float() / 255.0
        f[:2] = 1.0 + 1e-6  # a white band: the first template row
        made.step(f, vtrans=1.0, vrot=0.5, dt=0.1)
    assert float(made.local_view.templates.max()) > 1.0  # the tolerance is needed
    RatSLAM(CFG).load_state_dict(made.state_dict(), image_shape=made.image_shape)


@pytest.mark.parametrize(
    "shape,message",
    [
        ((4, 64), r"image_shape = \(4, 64\) does not fit the templates: image: a 4x64 image .* smaller"),
        ((16, 31), r"image_shape = \(16, 31\) does not fit the templates"),
        ((16, 80), r"image_shape = \(16, 80\) gives vtrans_image_\* crops 80 columns wide, but "
                   r"'visual_odometry.prev_trans' has 64"),
        ((16, 64, 4), r"image_shape = \(16, 64, 4\): expected None, \(H, W\) or \(H, W, 3\)"),
        ((16, 64, 1), r"expected None, \(H, W\) or \(H, W, 3\)"),
        ((0, 64), r"image_shape = \(0, 64\): expected"),
        ((16.0, 64), r"image_shape = \(16.0, 64\): expected"),
        ((True, 64), r"expected None"),
        ((16,), r"image_shape = \(16,\): expected"),
        ("16x64", r"image_shape = '16x64': expected"),
    ],
)  # fmt: skip
def test_image_shapes_that_do_not_fit_the_templates_or_the_odometry_are_refused(good, shape, message):
    target = _target()
    before = _copy(target)
    with pytest.raises(ValueError, match=message):
        target.load_state_dict(dict(good), image_shape=shape)
    assert _unchanged(target, before)


def test_image_shapes_that_fit_load():
    slam = _target()
    for shape, stored in (
        ([16, 64], (16, 64)),
        ((16, 64, 3), (16, 64, 3)),
        (None, None),
        ((40, 64), (40, 64)),
    ):
        other = RatSLAM(CFG, batch_size=(2,))
        other.load_state_dict(slam.state_dict(), image_shape=shape)
        assert other.image_shape == stored
    # without saved odometry profiles any frame the templates fit in is accepted
    state = {k: v for k, v in slam.state_dict().items()}
    state["visual_odometry.prev_trans"] = state["visual_odometry.prev_rot"] = torch.zeros(2, 0)
    other = RatSLAM(CFG, batch_size=(2,))
    other.load_state_dict(state, image_shape=(16, 80))
    assert other.image_shape == (16, 80)


# ------------------------------------------------------------------------------------------ map files
def _saved(tmp_path, backend: str = "torch", name: str = "map.safetensors"):
    slam = _drive(RatSLAM(CFG, batch_size=(2,), backend=backend), _loop_frames(12, seed=7, laps=1.5))
    return slam, slam.save(tmp_path / name)


def _rewrite(path, out, meta=None, tensors=None, reseal=True):
    """A copy of map file ``path`` with ``meta(metadata)`` / ``tensors(tensors)`` applied; ``reseal``
    recomputes the checksums the file carries (as a writer with a bug, not a damaged disk, would)."""
    with safe_open(str(path), "pt") as f:
        m = dict(f.metadata())
    t = load_file(str(path))
    if meta:
        meta(m)
    if tensors:
        tensors(t)
    if reseal and "checksum" in m:
        m["checksum"] = tensors_checksum(t)
    if reseal and "metadata_checksum" in m:
        m["metadata_checksum"] = metadata_checksum(m)
    save_file(t, str(out), metadata=m)
    return out


def _meta_set(key, value):
    def edit(m):
        m[key] = value

    return edit


def _config_set(key, value):
    def edit(m):
        c = json.loads(m["config"])
        c[key] = value
        m["config"] = json.dumps(c)

    return edit


def test_file_metadata_is_checked_against_the_tensors_before_anything_is_built(tmp_path):
    _, path = _saved(tmp_path)
    shape_of = r"'local_view.templates' has shape \(2, 12, 8, 32\), but "
    cases = [
        (_meta_set("image_shape", "[4, 64]"), r"RatSLAM.load_state_dict: image_shape = \(4, 64\) does not"),
        (
            _meta_set("image_shape", "[16, 64, 4]"),
            r"metadata 'image_shape' = \[16, 64, 4\]: expected \[H, W, 3",
        ),
        (
            _config_set("template_x_size", 40),
            shape_of + r"the metadata 'config' gives \(template_y_size, template_x_size\) = \(8, 40\)",
        ),
        (
            _config_set("pc_dim_xy", 99999),  # refused before a 99999^2 grid is allocated
            r"'pose_cells.activity' has shape \(2, 11, 11, 36\), but the metadata 'config' gives",
        ),
        (
            _meta_set("batch_size", "[1000000000000]"),
            r"but metadata 'batch_size' = \[1000000000000\] gives 1000000000000 streams",
        ),
        (
            _meta_set("batch_size", "[3]"),
            r"has shape \(2,.*\), but metadata 'batch_size' = \[3\] gives 3 streams",
        ),
        (
            _meta_set("dtype", "float64"),
            r"LocalViewCells.load_state_dict: 'templates' has dtype torch.float32",
        ),
    ]
    for i, (edit, message) in enumerate(cases):
        bad = _rewrite(path, tmp_path / f"bad{i}.safetensors", meta=edit)
        with pytest.raises(ValueError, match=message) as e:
            RatSLAM.load(bad)
        assert str(bad) in str(e.value)
        # the same edit without the checksum resealed: the metadata checksum refuses it first
        raw = _rewrite(path, tmp_path / f"raw{i}.safetensors", meta=edit, reseal=False)
        with pytest.raises(ValueError, match="do not match the metadata_checksum saved with it"):
            RatSLAM.load(raw)


def test_bad_values_in_a_file_are_refused_naming_the_file_and_the_field(tmp_path):
    _, path = _saved(tmp_path)

    def negative(t):
        t["pose_cells.activity"][0, 1, 1, 1] = -0.5

    def dangling(t):
        t["experience_map.exp_vt"][0, 2] = 12

    for i, (edit, message) in enumerate(
        [(negative, r"'activity' has values down to -0.5"), (dangling, r"'experience_map.exp_vt' refers to")]
    ):
        bad = _rewrite(path, tmp_path / f"v{i}.safetensors", tensors=edit)
        with pytest.raises(ValueError, match=message) as e:
            RatSLAM.load(bad)
        assert str(e.value).startswith(f"map file {str(bad)!r}: ")


def _raw(path):
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def _pack(header, body: bytes) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    raw += b" " * ((8 - len(raw) % 8) % 8)
    return struct.pack("<Q", len(raw)) + raw + body


def _header_cases(path) -> dict[str, bytes]:
    """Hand-written header damage: name -> file bytes."""
    header, body = _raw(path)
    data = path.read_bytes()
    n = len(data) - len(body)
    first = sorted(k for k in header if k != "__metadata__")[0]

    def edited(fn):
        h = json.loads(json.dumps(header))
        fn(h)
        return _pack(h, body)

    def entry(**change):
        def fn(h):
            for k, v in change.items():
                if v is None:
                    del h[first][k]
                else:
                    h[first][k] = v

        return edited(fn)

    cases = {
        "empty file": b"",
        "4 bytes": data[:4],
        "length only": data[:8],
        "header cut": data[: n // 2],
        "header end cut": data[: n - 1],
        "no data": data[:n],
        "data cut": data[:-1],
        "header length 0": struct.pack("<Q", 0) + data[8:],
        "header length 2**63": struct.pack("<Q", 2**63) + data[8:],
        "header length past the end": struct.pack("<Q", len(data)) + data[8:],
        "header length short": struct.pack("<Q", n - 16) + data[8:],
        "not UTF-8": _pack(b"\xff\xfe" + json.dumps(header).encode()[2:], body),
        "JSON list": _pack([1, 2, 3], body),
        "JSON string": _pack("header", body),
        "deep nesting": _pack(b"[" * 100_000 + b"]" * 100_000, body),
        "no metadata": edited(lambda h: h.pop("__metadata__")),
        "metadata a list": edited(lambda h: h.update({"__metadata__": ["format"]})),
        "tensor entry an int": edited(lambda h: h.update({first: 5})),
        "no dtype": entry(dtype=None),
        "no shape": entry(shape=None),
        "no data_offsets": entry(data_offsets=None),
        "data_offsets a string": entry(data_offsets="0-8"),
        "one data_offset": entry(data_offsets=[0]),
        "negative data_offset": entry(data_offsets=[-8, 8]),
        "reversed data_offsets": entry(data_offsets=[8, 0]),
        "data_offsets past the end": entry(data_offsets=[0, 10**9]),
        "negative shape": entry(shape=[-2]),
        "shape of floats": entry(shape=[2.0]),
        "unknown dtype": entry(dtype="F33"),
        "other dtype": entry(dtype="I32"),
    }
    meta = header["__metadata__"]
    for key in meta:
        cases[f"metadata {key} missing"] = edited(lambda h, k=key: h["__metadata__"].pop(k))
        for bad in (2, [1], {"a": 1}, None, True):
            cases[f"metadata {key} = {bad!r}"] = edited(
                lambda h, k=key, v=bad: h["__metadata__"].update({k: v})
            )
        for bad in ("", "[]", "{}", "null", "[1,2", '"x"', "-1", "1e400", "[" * 50 + "]" * 50):
            if bad == meta[key]:
                continue
            cases[f"metadata {key} = {bad[:12]!r}"] = edited(
                lambda h, k=key, v=bad: h["__metadata__"].update({k: v})
            )
    return cases


def _equal(a: RatSLAM, b: RatSLAM) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return (
        sa.keys() == sb.keys()
        and all(torch.equal(sa[k], sb[k]) for k in sa)
        and (a.config, a.batch_size, a.dtype, a.image_shape, a.backend, a.pose_cell_method)
        == (b.config, b.batch_size, b.dtype, b.image_shape, b.backend, b.pose_cell_method)
    )


def _outcome(p, original: RatSLAM | None) -> str:
    """``"refused"`` (a ValueError naming the file), ``"equal"`` (loads as ``original``), or ``"loaded"``
    (loads, differently). Any other exception propagates and fails the test."""
    try:
        loaded = RatSLAM.load(p)
    except ValueError as e:
        assert str(p) in str(e), str(e)
        return "refused"
    return "equal" if original is not None and _equal(loaded, original) else "loaded"


def _mutations(data: bytes, header_end: int, count: int, seed: int) -> list[bytes]:
    """``count`` seeded header mutations: a flipped bit, a replaced, deleted or inserted byte, or a swap
    of two bytes, anywhere in the length prefix or the JSON header."""
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        b = bytearray(data)
        pos = rng.randrange(0, header_end)
        kind = rng.randrange(5)
        if kind == 0:
            b[pos] ^= 1 << rng.randrange(8)
        elif kind == 1:
            b[pos] = rng.randrange(256)
        elif kind == 2:
            del b[pos]
        elif kind == 3:
            b.insert(pos, rng.randrange(256))
        else:
            other = rng.randrange(8, header_end)
            b[pos], b[other] = b[other], b[pos]
        out.append(bytes(b))
    return out


def test_damaged_headers_raise_only_value_errors_or_load_unchanged(tmp_path):
    """Every header mutation of a version-2 file is refused with a ValueError naming the file, or, where
    it touches nothing the map is built from (padding, a description, the package version), loads equal
    to the original: config, batch, dtype, image shape and backend are covered by metadata_checksum."""
    original, path = _saved(tmp_path)
    original = RatSLAM.load(path)
    data = path.read_bytes()
    header_end = len(data) - len(_raw(path)[1])
    outcomes = {"refused": 0, "equal": 0, "loaded": 0}
    p = tmp_path / "case.safetensors"
    for name, raw in _header_cases(path).items():
        p.write_bytes(raw)
        got = _outcome(p, original)
        outcomes[got] += 1
        harmless = name == "metadata package_version missing"
        harmless |= (
            name.startswith("metadata package_version = '") or name == "metadata metadata_checksum missing"
        )
        assert got == ("equal" if harmless else "refused"), name
    for i, raw in enumerate(_mutations(data, header_end, 200, seed=0)):
        p.write_bytes(raw)
        got = _outcome(p, original)
        outcomes[got] += 1
        assert got in ("refused", "equal"), i
    assert outcomes["loaded"] == 0 and outcomes["refused"] > 150 and outcomes["equal"] > 0


def test_hand_written_metadata_errors_name_the_entry(tmp_path):
    """Wrong metadata written by a writer with a bug (checksums resealed, so each entry's own check
    answers): every entry's type and value is checked."""
    _, path = _saved(tmp_path)
    cases = [
        ("config", "[1, 2]", r"metadata 'config' is a JSON list: expected an object"),
        ("config", '"irat"', r"metadata 'config' is a JSON str: expected an object"),
        ("config", "{", r"metadata 'config' = '\{' is not valid JSON"),
        ("config", '{"no_such_key": 1}', r"metadata 'config': RatSLAMConfig: unknown key 'no_such_key'"),
        ("config", '{"pc_dim_xy": "many"}', r"metadata 'config': RatSLAMConfig.pc_dim_xy = 'many'"),
        ("config", '{"pc_dim_xy": [3]}', r"metadata 'config': RatSLAMConfig.pc_dim_xy"),
        ("batch_size", "[0]", r"metadata 'batch_size' = \[0\]: expected a list of positive integers"),
        ("batch_size", "[2.5]", r"metadata 'batch_size' = \[2.5\]"),
        ("batch_size", "[true, 2]", r"metadata 'batch_size' = \[True, 2\]"),
        ("batch_size", '{"B": 2}', r"metadata 'batch_size' = \{'B': 2\}"),
        ("image_shape", "[16]", r"metadata 'image_shape' = \[16\]: expected null, \[H, W\] or \[H, W, 3\]"),
        ("image_shape", "[16, -64]", r"metadata 'image_shape' = \[16, -64\]"),
        ("image_shape", '["16", 64]', r"metadata 'image_shape' = \['16', 64\]"),
        ("dtype", "float16", r"metadata 'dtype' = 'float16': expected one of \('float32', 'float64'\)"),
        ("pose_cell_method", "fast", r"metadata 'pose_cell_method' = 'fast': expected one of \('auto', 'fu"),
        ("backend", "cuda", r"metadata 'backend' = 'cuda': expected one of \('numba', 'torch'\)"),
        ("extra", "[]", r"metadata 'extra' is a JSON list: expected an object"),
        ("fields", "null", r"metadata 'fields' is not a JSON object of descriptions"),
        ("fields", '{"a": 1}', r"metadata 'fields' is not a JSON object of descriptions"),
        ("format_version", "two", r"format_version 'two' is not an integer"),
        ("format_version", "0", r"has an invalid format_version 0"),
        ("format_version", "3", r"has format_version 3, newer than this package supports"),
    ]  # fmt: skip
    for i, (key, value, message) in enumerate(cases):
        bad = _rewrite(path, tmp_path / f"m{i}.safetensors", meta=_meta_set(key, value))
        with pytest.raises(ValueError, match=message) as e:
            RatSLAM.load(bad)
        assert str(bad) in str(e.value), (key, value)
    for key in ("config", "batch_size", "dtype", "image_shape"):
        bad = _rewrite(path, tmp_path / f"missing_{key}.safetensors", meta=lambda m, k=key: m.pop(k))
        with pytest.raises(ValueError, match=rf"incomplete metadata: missing '{key}'"):
            RatSLAM.load(bad)


def test_damaged_headers_of_version_1_files_raise_only_value_errors(tmp_path):
    """A version-1 file has no checksums: a header mutation is refused or loads (then with the same
    tensors, which the header cannot change without safetensors or the state checks refusing it)."""
    from pathlib import Path

    path = Path(__file__).parent / "data" / "map_v1" / "slam_b2_f32.safetensors"
    ref = load_file(str(path))
    data = path.read_bytes()
    header_end = len(data) - len(_raw(path)[1])
    p = tmp_path / "case.safetensors"
    refused = 0
    for raw in _mutations(data, header_end, 200, seed=1):
        p.write_bytes(raw)
        try:
            loaded = RatSLAM.load(p)
        except ValueError as e:
            assert str(p) in str(e), str(e)
            refused += 1
            continue
        state = loaded.state_dict()
        assert all(torch.equal(state[k], ref[k]) for k in ref)
    assert refused > 100


def test_every_flipped_data_bit_is_refused(tmp_path):
    """48 seeded single-bit flips spread over the tensor data (every tensor's bytes are hit): each one is
    refused by the checksum."""
    _, path = _saved(tmp_path)
    data = path.read_bytes()
    header, body = _raw(path)
    start = len(data) - len(body)
    rng = random.Random(0)
    spans = sorted(
        v["data_offsets"] for k, v in header.items() if k != "__metadata__" and v["data_offsets"][1]
    )
    positions = [start + rng.randrange(a, b) for a, b in spans]  # one flip in every non-empty tensor
    positions += [rng.randrange(start, len(data)) for _ in range(48 - len(positions))]
    assert len(positions) == 48 and len(spans) > 20
    for i, pos in enumerate(positions):
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{i}.safetensors"
        p.write_bytes(bytes(bad))
        with pytest.raises(ValueError, match="is damaged: its data do not match the checksum") as e:
            RatSLAM.load(p)
        assert str(p) in str(e.value)


# --------------------------------------------------------------------------------------------- backend
def _continuation(tmp_path, backend: str):
    """An uninterrupted run and one saved after 17 frames, loaded with the defaults and continued."""
    frames = _loop_frames(12, seed=7, laps=3)
    pair = [torch.stack([f, f.flip(1)]) for f in frames]
    ref = RatSLAM(CFG, batch_size=(2,), backend=backend)
    ref_out = [ref.step(p, vtrans=1.0, vrot=0.5, dt=0.1) for p in pair]
    first = RatSLAM(CFG, batch_size=(2,), backend=backend)
    for p in pair[:17]:
        first.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
    path = first.save(tmp_path / f"{backend}.safetensors")
    return ref, ref_out, pair, path


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_a_map_continues_on_the_backend_it_was_made_with(tmp_path, monkeypatch, backend):
    if backend == "numba":
        pytest.importorskip("numba")
    monkeypatch.delenv("TORCHRL_RATSLAM_BACKEND", raising=False)
    ref, ref_out, pair, path = _continuation(tmp_path, backend)
    assert read_metadata(path)["backend"] == backend
    resumed = RatSLAM.load(path)  # backend="auto": the recorded one, whatever "auto" resolves to here
    assert resumed.backend == backend
    assert (
        resumed.pose_cells.backend == resumed.local_view.backend == resumed.experience_map.backend == backend
    )
    for i, p in enumerate(pair[17:], start=17):
        out = resumed.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
        for k in out.keys():
            assert torch.equal(out[k], ref_out[i][k]), (i, k)
    for k, v in ref.state_dict().items():
        assert torch.equal(resumed.state_dict()[k], v), k


def test_another_backend_is_honoured_with_a_warning(tmp_path, monkeypatch):
    pytest.importorskip("numba")
    _, _, _, path = _continuation(tmp_path, "torch")
    with pytest.warns(
        UserWarning, match=r"made with backend 'torch'; continuing with 'numba' as asked: results"
    ):
        slam = RatSLAM.load(path, backend="numba")
    assert slam.backend == "numba"
    # a numba map where numba cannot run: "auto" warns and continues on torch
    numba_map = _saved(tmp_path, backend="numba", name="numba.safetensors")[1]
    import torchrl_ratslam.backends as backends

    monkeypatch.setattr(backends, "_HAVE_NUMBA", False)
    with pytest.warns(
        UserWarning, match=r"made with backend 'numba', which cannot run here .*continuing with 'torch'"
    ):
        slam = RatSLAM.load(numba_map)
    assert slam.backend == "torch"


def test_files_without_a_recorded_backend_resolve_it_as_before(tmp_path, monkeypatch):
    from pathlib import Path

    v1 = Path(__file__).parent / "data" / "map_v1" / "slam_b2_f32.safetensors"
    monkeypatch.setenv("TORCHRL_RATSLAM_BACKEND", "torch")
    assert RatSLAM.load(v1).backend == "torch"
    _, path = _saved(tmp_path, backend="torch")
    old = _rewrite(
        path, tmp_path / "old.safetensors", meta=lambda m: (m.pop("backend"), m.pop("metadata_checksum"))
    )
    assert RatSLAM.load(old, backend="torch").backend == "torch"


# ---------------------------------------------------------------------------------- the declarations
def test_bounds_and_references_are_declared_and_described():
    spec = StateSpec(
        "Toy",
        {
            "p": Field(("B", "N"), low=0.0, high=1.0),
            "w": Field(("B",), low=0.0),
            "n": Field(("B",), "int64", count_of="N"),
        },
        slots={"N": "n"},
    )
    ok = {
        "p": torch.tensor([[0.0, 1.0], [0.5, 9.0]]),
        "w": torch.tensor([0.0, 3.0]),
        "n": torch.tensor([2, 1]),
    }
    spec.validate(ok, 2, {}, torch.float32)  # 9.0 is padding of stream 1
    for key, value, message in [
        ("p", torch.tensor([[0.0, 1.0 + 2 * BOUND_TOLERANCE], [0.5, 0.0]]), r"'p' has values up to 1.00002"),
        (
            "p",
            torch.tensor([[-1.0, 1.0], [0.5, 0.0]]),
            r"'p' has values down to -1: expected values in \[0, 1\]",
        ),
        ("w", torch.tensor([0.0, -3.0]), r"'w' has values down to -3: expected values >= 0"),
    ]:
        with pytest.raises(ValueError, match=message):
            spec.validate({**ok, key: value}, 2, {}, torch.float32)
    assert spec.fields["p"].describe() == "(B, N) float in [0, 1]: "
    assert spec.fields["w"].describe() == "(B,) float >= 0: "
    with pytest.raises(ValueError, match="low / high apply to float fields"):
        Field(("B",), "int64", low=0.0)
    with pytest.raises(ValueError, match="low=1.0 > high=0.0"):
        Field(("B",), low=1.0, high=0.0)
    fields = RatSLAM(CFG).state_fields()  # the map files' 'fields' metadata
    assert fields["pose_cells.activity"].startswith("(B, X, Y, TH) float >= 0: pose-cell activity")
    assert fields["local_view.templates"].startswith("(B, T, ty, tx) float in [0, 1]: stored view templates")
    assert fields["experience_map.exp_pose"].startswith("(B, N, 3) float: map pose")


def test_refs_check_ids_in_used_slots_and_equal_counts():
    exps = StateSpec(
        "E", {"vt": Field(("B", "N"), "int64", minimum=-1), "n": Field(("B",), "int64", count_of="N")},
        slots={"N": "n"},
    )  # fmt: skip
    views = StateSpec("V", {"count": Field(("B",), "int64"), "assoc": Field(("B",), "int64")})
    e, v = exps.allocate(2, {"N": 3}), views.allocate(2)
    e["vt"] = torch.tensor([[0, 1, 9], [-1, 2, 2]])
    e["n"] = torch.tensor([2, 2])  # slot 2 is padding: its 9 is not an id
    v["count"] = torch.tensor([2, 3])
    v["assoc"] = torch.tensor([2, 3])
    refs = [Ref("e.vt", "v.count"), Ref("v.assoc", "v.count", same=True)]
    check_refs({"e": e, "v": v}, refs, "t")  # -1 is "none", 2 < 3 in stream 1
    v["count"] = torch.tensor([2, 2])
    with pytest.raises(ValueError, match=r"'e.vt' refers to .* \(stream 1 has 2, 'v.count' is 2\)"):
        check_refs({"e": e, "v": v}, refs[:1], "t")
    with pytest.raises(ValueError, match=r"'v.assoc' = 3 in stream 1 differs from 'v.count' = 2"):
        check_refs({"e": e, "v": v}, refs[1:], "t")


def test_a_transform_map_file_gets_the_same_value_checks(tmp_path):
    """RatSLAMTransform.save / load go through RatSLAM.save / load_with_extra: a bad value in the map part
    is refused naming the file and the field, and the transform keeps its map, graph and nodes."""
    from test_transform import _maze_env

    acts = torch.randint(0, 4, (12,), generator=torch.Generator().manual_seed(6))
    env = _maze_env("blodgett")
    td = env.reset()
    for a in acts:
        td = env.step(td.set("action", a[None]))["next"]
    path = env.transform.save(tmp_path / "maze.safetensors")
    assert read_metadata(path)["backend"] == env.transform.slam.backend

    def bad(t):
        t["local_view.templates"][0, 0, 0, 0] = NAN

    broken = _rewrite(path, tmp_path / "broken.safetensors", tensors=bad)
    other = _maze_env("blodgett")
    other.reset()
    for a in acts[:5]:
        other.step(other.reset().set("action", a[None]))
    before = _copy(other.transform.slam)
    graph = {k: v.clone() for k, v in other.transform.graph.state_dict().items()}
    node = other.transform._node.clone()
    with pytest.raises(
        ValueError, match=r"LocalViewCells.load_state_dict: 'templates' contains non-finite"
    ) as e:
        other.transform.load(broken)
    assert str(e.value).startswith(f"map file {str(broken)!r}: ")
    assert _unchanged(other.transform.slam, before) and torch.equal(other.transform._node, node)
    assert all(torch.equal(v, other.transform.graph.state_dict()[k]) for k, v in graph.items())
    other.transform.load(path)  # the good file loads
    assert _equal(other.transform.slam, env.transform.slam)
