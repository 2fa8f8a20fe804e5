"""RatSLAMConfig: presets, validation naming the key, OpenRatSLAM config files."""

from __future__ import annotations

import warnings

import pytest

from torchrl_ratslam.ratslam import PRESETS, RatSLAMConfig

IRAT_FILE = """[general]
topic_root=irat_red

[ratslam]
image_crop_y_max=150
template_x_size=60
template_y_size=20
vt_shift_match = 4
vt_step_match = 1
vt_match_threshold = 0.03
vt_active_decay = 1.0

pc_dim_xy = 11
pc_vt_inject_energy = 0.1
pc_cell_x_size = 0.015

exp_delta_pc_threshold = 2
exp_loops=20
exp_initial_em_deg=140

[draw]
enable=1
vt_window_width=416
media_path=@MEDIA_PATH@
image_file=irat_sm.tga
"""


def test_defaults_are_openratslam_code_defaults():
    c = RatSLAMConfig()
    assert (c.pc_dim_xy, c.pc_dim_th, c.pc_w_e_dim, c.pc_w_i_dim) == (21, 36, 7, 5)
    assert (c.pc_w_e_var, c.pc_w_i_var, c.pc_global_inhib) == (1.0, 2.0, 2e-5)
    assert (c.vt_match_threshold, c.vt_shift_match, c.vt_step_match) == (0.03, 25, 5)
    assert (c.exp_correction, c.exp_loops, c.exp_initial_em_deg) == (0.5, 10, 90.0)
    assert RatSLAMConfig.from_preset("openratslam") == c


def test_thesis_table_2_presets():
    vt = RatSLAMConfig.from_preset("virtual_tour")
    assert (vt.pc_dim_xy, vt.pc_dim_th, vt.template_x_size, vt.template_y_size) == (80, 35, 128, 32)
    assert (vt.vt_match_threshold, vt.pc_vt_inject_energy, vt.exp_loops, vt.exp_initial_em_deg) == (
        0.05,
        0.06,
        250,
        140.0,
    )
    lab = RatSLAMConfig.from_preset("lab_tour")
    assert (lab.vtrans_image_x_min, lab.vtrans_image_x_max, lab.camera_fov_deg) == (80, 560, 50.0)
    assert (lab.template_x_size, lab.template_y_size, lab.pc_vt_inject_energy) == (80, 60, 0.5)
    nc = RatSLAMConfig.from_preset("newcollege")
    assert nc.vt_panoramic and nc.vt_patch_normalise == 2 and nc.exp_loops == 100
    assert set(PRESETS) == {
        "openratslam",
        "irat",
        "stlucia",
        "newcollege",
        "virtual_tour",
        "lab_tour",
        "maze",
        "rat_room",
    }


def test_openratslam_file_reader_matches_preset(tmp_path):
    path = tmp_path / "config_irataus.txt.in"
    path.write_text(IRAT_FILE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ROS-only keys and sections must not warn
        cfg = RatSLAMConfig.from_openratslam_file(path)
    assert cfg == RatSLAMConfig.from_preset("irat")
    assert cfg.exp_delta_pc_threshold == 2.0 and isinstance(cfg.exp_loops, int)


def test_openratslam_file_unknown_key_warns_and_alias_accepted(tmp_path):
    path = tmp_path / "cfg.txt"
    path.write_text("[ratslam]\nvt_patch_normalization=3\nbogus_key=7\n")
    with pytest.warns(UserWarning, match="bogus_key"):
        cfg = RatSLAMConfig.from_openratslam_file(path)
    assert cfg.vt_patch_normalise == 3


def test_openratslam_file_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        RatSLAMConfig.from_openratslam_file(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("[ratslam]\npc_dim_xy = eleven\n")
    with pytest.raises(ValueError, match="pc_dim_xy"):
        RatSLAMConfig.from_openratslam_file(bad)


@pytest.mark.parametrize(
    "kwargs,key",
    [
        (dict(pc_dim_xy=0), "pc_dim_xy"),
        (dict(pc_w_e_dim=4), "pc_w_e_dim"),
        (dict(pc_cell_x_size=0.0), "pc_cell_x_size"),
        (dict(vt_match_threshold=-0.1), "vt_match_threshold"),
        (dict(exp_correction=1.5), "exp_correction"),
        (dict(camera_fov_deg=float("nan")), "camera_fov_deg"),
        (dict(pc_dim_th=3.5), "pc_dim_th"),
        (dict(vt_panoramic=2), "vt_panoramic"),
        (dict(image_crop_x_min=10, image_crop_x_max=5), "image_crop_x_max"),
        (dict(template_x_size=20, vt_shift_match=10), "vt_shift_match"),
        (dict(pc_path_integration_order="translate"), "pc_path_integration_order"),
        (dict(exp_view_angle=1), "exp_view_angle"),
        (dict(exp_relaxation="gs"), "exp_relaxation"),
        (dict(exp_first_experience=""), "exp_first_experience"),
    ],
)
def test_validation_names_the_key(kwargs, key):
    with pytest.raises(ValueError, match=key):
        RatSLAMConfig(**kwargs)


def test_from_dict_strict_and_replace():
    with pytest.raises(ValueError, match="unknown key 'pc_dimxy'"):
        RatSLAMConfig.from_dict({"pc_dimxy": 3})
    c = RatSLAMConfig.from_preset("irat", exp_loops=3)
    assert c.exp_loops == 3 and c.replace(pc_dim_xy=13).pc_dim_xy == 13
    with pytest.raises(ValueError, match="unknown preset"):
        RatSLAMConfig.from_preset("mars")
    assert RatSLAMConfig.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_hydra_yaml_presets_equal_the_python_presets(name):
    """``conf/ratslam/NAME.yaml`` lists every key and equals ``RatSLAMConfig.from_preset(NAME)``."""
    from pathlib import Path

    import yaml

    import torchrl_ratslam

    path = Path(torchrl_ratslam.__file__).parent / "conf" / "ratslam" / f"{name}.yaml"
    values = yaml.safe_load(path.read_text())
    assert set(values) == set(RatSLAMConfig().to_dict())
    assert RatSLAMConfig.from_dict(values) == RatSLAMConfig.from_preset(name)


def test_choice_keys_read_from_openratslam_files(tmp_path):
    f = tmp_path / "c.txt"
    f.write_text("[ratslam]\npc_path_integration_order = translate_rotate\nexp_view_angle=injection")
    c = RatSLAMConfig.from_openratslam_file(f)
    assert (c.pc_path_integration_order, c.exp_view_angle) == ("translate_rotate", "injection")
