"""The configs of configs/ and the built-in jobs' schemas: every config loads and validates,
every job's defaults print a complete config, and the library's parameter dataclasses are
the config sections (one definition of each default and range)."""

import dataclasses
from pathlib import Path

import pytest

from granjax.io.config import ConfigError, dump_config, from_dict, read_yaml, to_dict
from granjax.jobs import BUILTIN_JOBS, get_job, list_jobs

REPO = Path(__file__).resolve().parents[2]
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))


def test_there_are_configs():
    assert len(CONFIGS) >= 10, CONFIGS


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_loads_validates_and_round_trips(path, tmp_path):
    raw = read_yaml(path)
    job = raw.pop("job")
    assert job in BUILTIN_JOBS  # the repository's configs name built-in jobs by plain names
    spec = get_job(job)
    cfg = from_dict(spec.schema, raw, source=str(path))
    for key, value in raw.items():  # every top-level value written in the file reached the config
        if not isinstance(value, dict) and not (isinstance(value, list) and value and isinstance(value[0], dict)):
            assert to_dict(getattr(cfg, key)) == value, key
    for key, section in raw.items():  # and every key of a section
        if isinstance(section, dict) and dataclasses.is_dataclass(getattr(cfg, key)):
            assert {k: to_dict(getattr(cfg, key))[k] for k in section} == section, key
    # the resolved config (as a run folder's config.yaml) loads back to an equal config
    out = tmp_path / "config.yaml"
    out.write_text(dump_config(cfg, job=job))
    again = read_yaml(out)
    assert again.pop("job") == job
    assert from_dict(spec.schema, again) == cfg


def test_builtin_jobs_are_listed_without_loading_and_load_under_their_name():
    assert [n for n, _ in list_jobs()] == sorted(BUILTIN_JOBS)
    for name, b in BUILTIN_JOBS.items():
        spec = b.load()
        assert spec.name == name and dataclasses.is_dataclass(spec.schema)
        assert get_job(name).doc == b.doc != ""


@pytest.mark.parametrize("name", sorted(BUILTIN_JOBS))
def test_defaults_are_a_complete_valid_config(name, tmp_path):
    spec = get_job(name)
    out = tmp_path / "d.yaml"
    out.write_text(dump_config(spec.schema(), job=name))
    data = read_yaml(out)
    assert data.pop("job") == name
    assert from_dict(spec.schema, data) == spec.schema()


def _fields(cls):
    return [f.name for f in dataclasses.fields(cls)]


def test_library_dataclasses_are_the_sections():
    from granjax.cloning import GAParams
    from granjax.latent import CPU_CONFIG, TrainConfig, VAEConfig
    from granjax.packing import Pluviation

    packing = get_job("packing").schema()
    assert type(packing.setup) is Pluviation and packing.setup == Pluviation()
    # every Pluviation parameter is a key of setup: (dim comes from the shapes)
    setup_keys = list(to_dict(packing)["setup"])
    assert setup_keys == [f for f in _fields(Pluviation) if f != "dim"]
    assert {"mu_wall", "global_damping", "dt", "bottom_gap"} <= set(setup_keys)
    for job in ("rca_packing_sweep", "ellipse_validation"):
        assert type(get_job(job).schema().setup) is Pluviation
    assert get_job("ellipse_validation").schema().setup == Pluviation(mu=0.0)
    for job in ("vae_train", "vae_latent_dim"):
        cfg = get_job(job).schema()
        assert cfg.model == CPU_CONFIG and type(cfg.model) is VAEConfig
        assert type(cfg.optim) is TrainConfig and cfg.optim == TrainConfig()
        assert list(to_dict(cfg)["optim"]) == [f for f in _fields(TrainConfig) if f != "seed"]
    sweep = get_job("rca_sweep").schema()
    assert type(sweep.ga) is GAParams and sweep.ga == GAParams()
    assert list(to_dict(sweep)["ga"]) == _fields(GAParams)


def _packing(setup: dict):
    return from_dict(get_job("packing").schema, {"setup": setup}, source="p.yaml")


def test_setup_ranges_come_from_pluviation():
    cfg = _packing({"mu_wall": 0.2, "global_damping": 0.5, "dt": 1e-4, "bottom_gap": 2.0})
    assert (cfg.setup.mu_wall, cfg.setup.global_damping, cfg.setup.dt, cfg.setup.bottom_gap) == (
        0.2, 0.5, 1e-4, 2.0)
    with pytest.raises(ConfigError, match=r"p.yaml: key 'setup.mu_wall': value -0.1 is out of range "
                                          r"\(allowed: \[0, inf\)\)"):
        _packing({"mu_wall": -0.1})
    with pytest.raises(ConfigError, match=r"key 'setup.e_n'.*\(allowed: \(0, 1\]\)"):
        _packing({"e_n": 1.5})
    # the same range, constructing the dataclass directly
    from granjax.packing import Pluviation
    with pytest.raises(ValueError, match=r"Pluviation.e_n = 1.5: expected in \(0, 1\]"):
        Pluviation(e_n=1.5)
    # the cross-field rule of Pluviation, named as a setup error
    with pytest.raises(ConfigError, match=r"key 'setup': invalid section: Pluviation: 20 grains per row"):
        _packing({"per_row": 20})
    # dim is the shapes' dimension, not a key of the config
    with pytest.raises(ConfigError, match=r"key 'setup.dim': is not a config key here"):
        _packing({"dim": 3})


def test_job_sets_dim_from_the_shapes():
    from granjax.jobs.packing import build_templates, setup_for

    cfg = from_dict(get_job("packing").schema, {"shapes": [{"kind": "sphere", "params": {"radius": 1.0},
                                                            "count": 4}]})
    tpl = build_templates(cfg)
    assert tpl.dim == 3 and setup_for(cfg, tpl.dim).dim == 3 and cfg.setup.dim == 2


def test_vae_and_ga_sections_validate_with_the_library_ranges():
    vae = get_job("vae_train").schema
    with pytest.raises(ConfigError, match=r"key 'optim.batch_size': value 0 is out of range"):
        from_dict(vae, {"optim": {"batch_size": 0}})
    with pytest.raises(ConfigError, match=r"key 'model.widths\[4\]': value 0 is out of range"):
        from_dict(vae, {"model": {"widths": [8, 16, 32, 64, 0]}})
    with pytest.raises(ConfigError, match=r"key 'optim.seed': is not a config key here"):
        from_dict(vae, {"optim": {"seed": 3}})
    cfg = from_dict(vae, {"seed": 3, "optim": {"clip_norm": 1.0}})
    assert cfg.optim.clip_norm == 1.0 and cfg.seed == 3
    sweep = get_job("rca_sweep").schema
    with pytest.raises(ConfigError, match=r"key 'ga': invalid section: GAParams.population = 7: expected "
                                          r"an even number"):
        from_dict(sweep, {"ga": {"population": 7}})
    with pytest.raises(ConfigError, match=r"key 'ga.p_mutate': value 1.5 is out of range \(allowed: \[0, 1\]\)"):
        from_dict(sweep, {"ga": {"p_mutate": 1.5}})


def test_a_partial_section_keeps_the_jobs_default():
    from granjax.latent import CPU_CONFIG

    cfg = from_dict(get_job("vae_train").schema, {"model": {"latent_dim": 4}})
    assert cfg.model == dataclasses.replace(CPU_CONFIG, latent_dim=4)  # not the thesis widths
    cfg = from_dict(get_job("ellipse_validation").schema, {"setup": {"spacing": 7.0}})
    assert cfg.setup.mu == 0.0 and cfg.setup.spacing == 7.0  # still frictionless


@pytest.mark.parametrize("data, key, fragment", [
    ({"measure": {"rve_diameter": float("inf")}}, "measure.rve_diameter", "value inf is not finite"),
    ({"seeds": [0, 1, 0]}, "seeds", "0 appears twice (entries 0 and 2)"),
    ({"setup": {"k_n": float("inf")}}, "setup.k_n", "is not finite"),
])
def test_packing_config_refuses_infinite_sizes_and_repeated_seeds(data, key, fragment):
    with pytest.raises(ConfigError) as info:
        from_dict(get_job("packing").schema, data, source="p.yaml")
    assert info.value.key == key and fragment in str(info.value) and "p.yaml" in str(info.value)


@pytest.mark.parametrize("job", ["ellipse_validation", "rca_packing_sweep"])
def test_other_seeded_jobs_refuse_repeated_seeds(job):
    with pytest.raises(ConfigError, match=r"key 'seeds': 3 appears twice"):
        from_dict(get_job(job).schema, {"seeds": [3, 3]})
