"""hrjax.config: shipped configs, --set overrides, validation errors, dict / JSON round trip."""

from __future__ import annotations

import dataclasses
import json

import pytest

from hrjax.config import (
    PAPER_TEXT_WEIGHTS,
    Config,
    DataConfig,
    apply_overrides,
    augment_start_step,
    available_configs,
    dumps,
    from_dict,
    get_value,
    load_config,
    section_replace,
    to_dict,
    validate,
)
from hrjax.errors import HrjaxError

SHIPPED = available_configs()


def test_the_documented_configs_are_shipped():
    expected = {
        "cpu_demo", "cpu_tiny", "cpu_small", "official_code", "paper_table3b_augmentation",
        "paper_table3a_single_posenet", "paper_table3a_stop_depth", "paper_table3a_all_depth_all_pose",
        "paper_table3c_3_posenets", "paper_table3c_4_posenets",
    }
    assert expected <= set(SHIPPED)
    assert not any(name.startswith("_") for name in SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_loads_validates_and_round_trips(name):
    config = load_config(name)
    assert isinstance(config, Config)
    assert config.name == name
    assert validate(config) is config
    assert from_dict(to_dict(config)) == config
    assert from_dict(json.loads(dumps(config))) == config  # tuples survive JSON lists


def test_paper_settings():
    """Section IV-A: 832x256, batch 4, lambda 0.15, Adam 1e-4, alpha_1 = 1 and alpha_4 = 2; alpha_2
    (L^GC) = 0.5 and alpha_3 (L^smooth) = 0.1 as the official code passes them (the text swaps
    the two; PAPER_TEXT_WEIGHTS restores its literal reading)."""
    config = load_config("paper_table3b_augmentation")
    assert (config.data.height, config.data.width, config.train.batch_size) == (256, 832, 4)
    loss = config.loss
    assert (loss.photometric_weight, loss.geometry_weight, loss.smoothness_weight, loss.augment_weight) == (
        1.0, 0.5, 0.1, 2.0)
    text = load_config("paper_table3b_augmentation", PAPER_TEXT_WEIGHTS).loss
    assert (text.geometry_weight, text.smoothness_weight) == (0.1, 0.5)
    assert loss.l1_weight == 0.15 and config.optim.learning_rate == 1e-4
    assert (config.optim.b1, config.optim.b2) == (0.9, 0.999)
    assert config.augment.enabled and config.model.num_pose_nets == 2
    assert load_config("paper_table3c_4_posenets").model.num_pose_nets == 4
    assert not load_config("paper_table3a_single_posenet").augment.enabled


def test_official_code_differs_where_the_code_does():
    paper, official = load_config("paper_table3b_augmentation"), load_config("official_code")
    assert official.loss.augment_weight == 1.0 and not official.augment.translation
    assert augment_start_step(official) == official.train.num_steps // 2 > 0
    assert official.loss.smoothness_normalization == "max"
    # PoseNetPWC2's initial w_r = -2.5 (hrjax's w_q = -3); otherwise the same networks.
    assert official.model == dataclasses.replace(paper.model, w_q_init=-2.5)


def test_official_code_augmentation_start_follows_the_step_count():
    """The official code switches augmentation on at half of the run, whatever its length."""
    assert augment_start_step(load_config("official_code", ["train.num_steps=40000"])) == 20000
    assert augment_start_step(load_config("official_code", ["train.num_steps=7"])) == 4
    late = load_config("official_code", ["train.num_steps=100", "augment.start_step=80"])
    assert augment_start_step(late) == 80  # the later of the two
    assert augment_start_step(load_config("cpu_tiny")) == 0
    with pytest.raises(HrjaxError, match="augment.start_fraction"):
        load_config("official_code", ["augment.start_fraction=1.5"])


def test_overrides_parse_by_field_type():
    config = load_config("cpu_tiny", [
        "loss.geometry_weight=0.2",
        "train.batch_size=8",
        "model.sync_batchnorm=false",
        "augment.translation=yes",
        "augment.rotation_sigma_deg=1,2.5,3",
        "data.sequences=00,01",
        "loss.compose_order=paper",
        "name=my run",
    ])
    assert config.loss.geometry_weight == 0.2 and isinstance(config.loss.geometry_weight, float)
    assert config.train.batch_size == 8 and isinstance(config.train.batch_size, int)
    assert config.model.sync_batchnorm is False and config.augment.translation is True
    assert config.augment.rotation_sigma_deg == (1.0, 2.5, 3.0)
    assert config.data.sequences == ("00", "01")
    assert config.loss.compose_order == "paper" and config.name == "my run"
    # everything not named keeps the file's value
    base = load_config("cpu_tiny")
    assert config.data.height == base.data.height and config.model.width == base.model.width
    assert get_value(config, "augment.rotation_sigma_deg") == (1.0, 2.5, 3.0)


def test_later_overrides_win_and_bracketed_tuples_parse():
    config = apply_overrides(Config(), ["train.seed=1", "train.seed=2", "augment.translation_clip=[0.1, 0.2, 0.3]"])
    assert config.train.seed == 2 and config.augment.translation_clip == (0.1, 0.2, 0.3)


@pytest.mark.parametrize("override, fragment", [
    ("loss.geometry_weight", "expected key=value"),
    ("loss.nonexistent=1", "unknown config key; loss has"),
    ("nosection.x=1", "unknown config key"),
    ("loss=1", "unknown config key"),
    ("a.b.c=1", "unknown config key"),
    ("train.batch_size=four", "cannot read as int"),
    ("train.batch_size=2.5", "cannot read as int"),
    ("loss.l1_weight=abc", "cannot read as float"),
    ("model.sync_batchnorm=maybe", "cannot read as bool"),
    ("augment.rotation_sigma_deg=1,2", "expected 3 comma-separated values"),
])
def test_bad_overrides_name_the_key(override, fragment):
    with pytest.raises(HrjaxError) as info:
        apply_overrides(Config(), [override])
    message = str(info.value)
    assert fragment in message
    assert override.split("=")[0] in message
    assert "\n" not in message


@pytest.mark.parametrize("override, key", [
    ("data.height=100", "data.height"),
    ("data.width=0", "data.width"),
    ("model.num_pose_nets=0", "model.num_pose_nets"),
    ("model.num_pose_nets=5", "model.num_pose_nets"),
    ("model.width=0", "model.width"),
    ("loss.num_scales=5", "loss.num_scales"),
    ("loss.l1_weight=1.5", "loss.l1_weight"),
    ("loss.compose_order=reverse", "loss.compose_order"),
    ("loss.smoothness_normalization=mean", "loss.smoothness_normalization"),
    ("augment.filler=magic", "augment.filler"),
    ("augment.probability=2", "augment.probability"),
    ("augment.dilation=4", "augment.dilation"),
    ("augment.rotation_clip_deg=1,-1,1", "augment.rotation_clip_deg"),
    ("data.dataset=imagenet", "data.dataset"),
    ("train.batch_size=0", "train.batch_size"),
    ("train.num_steps=-1", "train.num_steps"),
    ("train.log_every=0", "train.log_every"),
    ("train.checkpoint_every=0", "train.checkpoint_every"),
    ("train.keep_checkpoints=0", "train.keep_checkpoints"),
    ("optim.learning_rate=0", "optim.learning_rate"),
    ("optim.schedule=exponential", "optim.schedule"),
    ("optim.final_fraction=1.5", "optim.final_fraction"),
    ("optim.final_fraction=-0.1", "optim.final_fraction"),
    ("optim.decay_start=1.0", "optim.decay_start"),
    ("optim.decay_start=-0.2", "optim.decay_start"),
])
def test_invalid_values_are_rejected_naming_the_key(override, key):
    with pytest.raises(HrjaxError) as info:
        apply_overrides(Config(name="probe"), [override])
    assert key in str(info.value) and "'probe'" in str(info.value)


def test_the_schedule_choices_and_its_clash_with_the_step_decay_are_one_line_errors():
    with pytest.raises(HrjaxError) as info:
        apply_overrides(Config(name="probe"), ["optim.schedule=exponential"])
    assert "expected one of constant, cosine, linear" in str(info.value)
    for schedule in ("cosine", "linear"):
        with pytest.raises(HrjaxError) as info:
            apply_overrides(Config(name="probe"), ["optim.decay_steps=100", f"optim.schedule={schedule}"])
        message = str(info.value)
        assert "optim.decay_steps" in message and "optim.schedule" in message and "\n" not in message
    # each alone is fine, and so is warm-up with a schedule
    apply_overrides(Config(), ["optim.decay_steps=100"])
    config = apply_overrides(Config(), ["optim.schedule=cosine", "optim.final_fraction=0.1", "optim.warmup_steps=10"])
    assert (config.optim.schedule, config.optim.final_fraction) == ("cosine", 0.1)


def test_a_config_json_from_before_the_schedule_reads_as_constant():
    data = to_dict(Config())
    for key in ("schedule", "final_fraction", "decay_start"):
        del data["optim"][key]
    assert from_dict(data).optim == Config().optim and Config().optim.schedule == "constant"


def test_replace_and_section_replace_validate():
    config = Config()
    assert section_replace(config, loss=dict(geometry_weight=0.3)).loss.geometry_weight == 0.3
    with pytest.raises(HrjaxError, match="data.height"):
        config.replace(data=DataConfig(height=33))
    with pytest.raises(HrjaxError, match="loss.num_scales"):
        section_replace(config, loss=dict(num_scales=0))
    assert dataclasses.is_dataclass(config) and config.replace() == config


def test_from_dict_rejects_unknown_keys():
    data = to_dict(Config())
    with pytest.raises(HrjaxError, match="unknown key 'colour'"):
        from_dict({**data, "colour": "red"})
    data["loss"]["alpha_9"] = 1.0
    with pytest.raises(HrjaxError, match="unknown keys in loss: alpha_9"):
        from_dict(data)


def test_user_config_files(tmp_path):
    good = tmp_path / "mine.py"
    good.write_text(
        "import dataclasses\n"
        "from hrjax.config import Config, TrainConfig\n"
        "def get_config():\n"
        "    return Config(name='mine', train=TrainConfig(batch_size=2))\n"
    )
    config = load_config(str(good), ["train.seed=5"])
    assert config.name == "mine" and config.train.batch_size == 2 and config.train.seed == 5

    cases = {
        "none.py": ("x = 1\n", "defines no get_config"),
        "broken.py": ("def get_config(:\n", "SyntaxError"),
        "raises.py": ("def get_config():\n    raise ValueError('nope')\n", "ValueError: nope"),
        "wrong.py": ("def get_config():\n    return {'name': 'x'}\n", "returned dict, not Config"),
        "invalid.py": (
            "from hrjax.config import Config, DataConfig\n"
            "def get_config():\n    return Config(data=DataConfig(height=30))\n",
            "data.height",
        ),
    }
    for name, (text, fragment) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(HrjaxError) as info:
            load_config(str(path))
        assert fragment in str(info.value), name
        if name != "invalid.py":
            assert str(path) in str(info.value)
    with pytest.raises(HrjaxError, match="does not exist"):
        load_config(str(tmp_path / "missing.py"))
    with pytest.raises(HrjaxError, match="unknown config 'no_such_config'; shipped configs: "):
        load_config("no_such_config")


def test_paper_configs_warn_when_trained_from_random_weights():
    """The paper's networks are ImageNet-initialised: its configs without encoder weights warn in
    one line naming the converter, unless random initialisation is asked for explicitly."""
    from hrjax.config import pretrained_warning
    from hrjax.train.state import pretrained_path

    for name in [n for n in SHIPPED if n.startswith("paper_")] + ["official_code"]:
        message = pretrained_warning(load_config(name))
        assert message and "\n" not in message and "tools/convert_resnet18.py" in message, name
        assert pretrained_warning(load_config(name, ["model.pretrained_encoder=none"])) is None
        assert pretrained_warning(load_config(name, ["model.pretrained_encoder=r18.npz"])) is None
    assert pretrained_warning(load_config("cpu_tiny")) is None  # small configs are random by design
    assert pretrained_path(load_config("cpu_tiny", ["model.pretrained_encoder=none"]).model) == ""
    assert pretrained_path(load_config("cpu_tiny", ["model.pretrained_encoder=r18.npz"]).model) == "r18.npz"
