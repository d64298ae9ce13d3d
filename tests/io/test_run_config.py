"""Config schemas: validation errors name the key, the source and the allowed range (capabilities X1–X2)."""

from dataclasses import dataclass
from typing import Literal

import pytest

from granjax.io.config import (ConfigError, apply_overrides, check_fields, describe, dump_config, from_dict,
                               load_config, param, read_yaml, to_dict)


@dataclass(frozen=True)
class Box:
    width: float = param(108.0, gt=0, unit="m", help="inner width")
    height: float = param(402.0, gt=0, unit="m")


@dataclass(frozen=True)
class Shape:
    kind: str = param("disk", choices=("disk", "ellipse"))
    params: dict[str, float] = param(default_factory=dict)


@dataclass(frozen=True)
class Pack:
    seed: int = param(0, ge=0)
    n_grains: int = param(900, ge=1, le=100000)
    restitution: float = param(0.4, gt=0, le=1)
    friction: float | None = param(None, ge=0)
    box: Box = param(default_factory=Box)
    shapes: tuple[Shape, ...] = param(default_factory=lambda: (Shape(),))
    gravity: tuple[float, float] = param((0.0, -9.81), unit="m/s²")
    integrator: Literal["verlet", "euler"] = "verlet"
    plot: bool = True

    def __post_init__(self):
        if self.n_grains < len(self.shapes):
            raise ValueError("n_grains must be at least the number of shapes")


def write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_loads_nested_sections_and_defaults(tmp_path):
    p = write(tmp_path, """
seed: 3
box: {width: 64}
shapes:
  - {kind: ellipse, params: {a: 2, b: 1}}
  - {kind: disk, params: {radius: 1.0}}
restitution: 1e-1        # YAML 1.1 reads this as a string; accepted as a number
gravity: [0, -9.81]
""")
    cfg = load_config(p, Pack)
    assert cfg.seed == 3 and cfg.box == Box(64.0, 402.0)
    assert isinstance(cfg.box.width, float)
    assert cfg.shapes[0] == Shape("ellipse", {"a": 2.0, "b": 1.0})
    assert cfg.restitution == 0.1 and cfg.gravity == (0.0, -9.81)
    assert cfg.n_grains == 900 and cfg.friction is None and cfg.integrator == "verlet"
    with pytest.raises(Exception):
        cfg.seed = 4  # frozen


@pytest.mark.parametrize("text, key, fragments", [
    ("box: {widht: 3}", "box.widht", ["unknown key", "did you mean 'width'", "keys width, height"]),
    ("seed: -1", "seed", ["out of range", "[0, inf)"]),
    ("box: {width: 0}", "box.width", ["out of range", "(0, inf) m"]),
    ("restitution: 1.5", "restitution", ["out of range", "(0, 1]"]),
    ("n_grains: 2.5", "n_grains", ["must be an integer", "[1, 100000]"]),
    ("n_grains: many", "n_grains", ["must be a number (int)", "str 'many'"]),
    ("plot: 1", "plot", ["true or false"]),
    ("shapes: [{kind: square}]", "shapes[0].kind", ["not one of the choices", "disk, ellipse"]),
    ("shapes: [{kind: disk, params: {r: x}}]", "shapes[0].params.r", ["must be a number"]),
    ("gravity: [0, -9.8, 1]", "gravity", ["exactly 2 entries"]),
    ("integrator: rk4", "integrator", ["not one of the choices", "'verlet', 'euler'"]),
    ("box: 5", "box", ["must be a mapping"]),
    ("friction: -0.1", "friction", ["out of range"]),
    ("restitution: .nan", "restitution", ["NaN"]),
])
def test_errors_name_key_file_and_range(tmp_path, text, key, fragments):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(p, Pack)
    err = info.value
    msg = str(err)
    assert err.key == key and f"key '{key}'" in msg
    assert str(p) in msg and err.source == str(p)
    for frag in fragments:
        assert frag in msg, msg
    assert isinstance(err, ValueError)


def test_cross_field_check_and_duplicate_keys(tmp_path):
    p = write(tmp_path, "n_grains: 1\nshapes: [{kind: disk}, {kind: ellipse}]\n")
    with pytest.raises(ConfigError, match="n_grains must be at least"):
        load_config(p, Pack)
    p = write(tmp_path, "seed: 1\nseed: 2\n")
    with pytest.raises(ConfigError, match=r"duplicate key at line 2"):
        load_config(p, Pack)
    with pytest.raises(ConfigError, match="not found"):
        read_yaml(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        read_yaml(write(tmp_path, "- 1\n- 2\n"))


def test_set_overrides_use_yaml_scalars_and_are_validated(tmp_path):
    p = write(tmp_path, "seed: 1\nshapes: [{kind: disk}, {kind: ellipse}]\n")
    cfg = load_config(p, Pack, ["box.width=64", "seed=7", "plot=false", "friction=null",
                                "shapes.1.kind=disk", "gravity=[0, -1.62]"])
    assert (cfg.box.width, cfg.seed, cfg.plot, cfg.friction) == (64.0, 7, False, None)
    assert cfg.shapes[1].kind == "disk" and cfg.gravity == (0.0, -1.62)
    # an override error names the override, not the file
    with pytest.raises(ConfigError) as info:
        load_config(p, Pack, ["box.width=-3"])
    assert info.value.source == "--set box.width=-3" and info.value.key == "box.width"
    assert "(0, inf) m" in str(info.value)
    with pytest.raises(ConfigError, match=r"--set box.depth=3: key 'box.depth': unknown key"):
        load_config(p, Pack, ["box.depth=3"])
    with pytest.raises(ConfigError, match="not an index"):
        load_config(p, Pack, ["shapes.5.kind=disk"])
    with pytest.raises(ConfigError, match="key.sub=value"):
        load_config(p, Pack, ["seed"])
    data, sources = apply_overrides({"a": {"b": 1}}, ["a.c=x"])
    assert data == {"a": {"b": 1, "c": "x"}} and sources == {("a", "c"): "--set a.c=x"}


def test_dump_round_trip(tmp_path):
    cfg = from_dict(Pack, {"seed": 5, "box": {"height": 200},
                           "shapes": [{"kind": "ellipse", "params": {"a": 2}}]})
    text = dump_config(cfg, job="pack")
    assert text.startswith("job: pack\n")
    p = write(tmp_path, text)
    assert read_yaml(p)["job"] == "pack"
    assert load_config(p, Pack, ignore=["job"]) == cfg
    listing = describe(Pack)
    assert "width: float = 108.0  [(0, inf) m]  # inner width" in listing


@dataclass(frozen=True)
class Material:
    """A library parameter class: ranges on the fields, checked on construction too."""

    dim: int = param(2, choices=(2, 3))
    stiffness: float = param(1e9, gt=0, unit="N/m")
    damping: float = param(0.0, ge=0, lt=1)
    sizes: tuple[int, ...] = param((4, 8), ge=1)
    skin: float | None = param(None, gt=0)
    label: str = "m"

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class Study:
    material: Material = param(default_factory=lambda: Material(damping=0.5), exclude=("dim",))
    seed: int = param(0, ge=0)


def test_check_fields_applies_the_param_ranges_on_construction():
    Material(skin=None, sizes=(1,), damping=0.0)  # bounds included where ge / le
    for bad, text in [(dict(stiffness=0.0), "Material.stiffness = 0.0: expected > 0"),
                      (dict(damping=1.0), "Material.damping = 1.0: expected in [0, 1)"),
                      (dict(sizes=(4, 0)), "Material.sizes = (4, 0): expected >= 1"),
                      (dict(dim=4), "Material.dim = 4: expected one of 2, 3"),
                      (dict(skin=-1.0), "Material.skin = -1.0: expected > 0"),
                      (dict(stiffness="stiff"), "Material.stiffness = 'stiff': expected > 0")]:
        with pytest.raises(ValueError) as err:
            Material(**bad)
        assert str(err.value) == text


def test_excluded_section_fields_are_no_config_keys(tmp_path):
    cfg = from_dict(Study, {"material": {"stiffness": 5.0}})
    # the section's default comes from the field's default (damping 0.5), not the class's
    assert cfg.material == Material(stiffness=5.0, damping=0.5) and cfg.material.dim == 2
    with pytest.raises(ConfigError, match=r"c.yaml: key 'material.dim': is not a config key here.*"
                                          r"\(allowed: keys stiffness, damping, sizes, skin, label\)"):
        from_dict(Study, {"material": {"dim": 3}}, source="c.yaml")
    with pytest.raises(ConfigError, match=r"key 'material.damping': value 1.5 is out of range \(allowed: \[0, 1\)\)"):
        from_dict(Study, {"material": {"damping": 1.5}})
    assert "dim" not in to_dict(Study())["material"]
    text = dump_config(Study(), job="study")
    assert "dim" not in text
    assert load_config(write(tmp_path, text), Study, ignore=["job"]) == Study()
    listing = describe(Study)
    assert "dim" not in listing
    assert "damping: float = 0.5  [[0, 1)]" in listing  # the section's default, the field's range


def test_files_that_are_not_configs_are_clear_errors(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(b"seed: 1\n# caf\xe9 au lait\n")
    with pytest.raises(ConfigError) as info:
        read_yaml(p)
    assert str(info.value) == (f"{p}: not UTF-8 text: byte 0xe9 at line 2 (offset 13); "
                               "save the config as UTF-8")
    with pytest.raises(ConfigError, match="is a folder, not a config file"):
        read_yaml(tmp_path)


@pytest.mark.parametrize("text, key, fragments", [
    ("box: {width: .inf}", "box.width", ["value inf is not finite", "finite, (0, inf) m"]),
    ("restitution: -.inf", "restitution", ["not finite"]),
    ("gravity: [0, .inf]", "gravity[1]", ["not finite"]),
])
def test_infinite_numbers_are_refused(tmp_path, text, key, fragments):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text), Pack)
    assert info.value.key == key
    for frag in fragments:
        assert frag in str(info.value)


@dataclass(frozen=True)
class Seeded:
    seeds: tuple[int, ...] = param((0,), ge=0, unique=True)

    def __post_init__(self):
        check_fields(self)


def test_unique_fields_refuse_a_repeated_value(tmp_path):
    assert load_config(write(tmp_path, "seeds: [0, 2, 1]"), Seeded).seeds == (0, 2, 1)
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, "seeds: [0, 2, 0]"), Seeded)
    assert info.value.key == "seeds"
    assert "0 appears twice (entries 0 and 2)" in str(info.value) and "distinct values" in str(info.value)
    with pytest.raises(ConfigError, match=r"--set seeds=\[1, 1\]: key 'seeds': 1 appears twice"):
        load_config(write(tmp_path, "seeds: [0]"), Seeded, ["seeds=[1, 1]"])
    with pytest.raises(ValueError, match=r"Seeded.seeds = \(3, 3\): 3 appears twice"):
        Seeded(seeds=(3, 3))


def test_an_override_error_names_the_override_also_in_lists_and_sections(tmp_path):
    p = write(tmp_path, "n_grains: 5\nshapes: [{kind: disk}, {kind: ellipse}]\n")
    with pytest.raises(ConfigError) as info:  # a list index in the override
        load_config(p, Pack, ["shapes.1.kind=square"])
    assert info.value.source == "--set shapes.1.kind=square" and info.value.key == "shapes[1].kind"
    with pytest.raises(ConfigError) as info:  # a cross-field rule broken by an override inside
        load_config(p, Pack, ["n_grains=1"])
    assert info.value.source == str(p)  # top level: the rule is the file's as much as the override's
