"""Resources take parameters: the strain tables' grid step is a run setting
(``--set strain_tables.grid_step_deg=...``) that every stage using the tables shares, that goes
into their key and the stages' provenance, and whose default is the grid (and the digests) of
before."""

import json

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.models import data, model, strain_tables
from pipeline.store import provenance
from pipeline.runner import resources, run as runner
from pipeline.errors import OptionError
from pipeline.recording import Provenance, create
from pipeline.runner.resources import StrainTablesParams
from pipeline.store.provenance import params_dict
from stages import maps as maps_stage
from stages import registry

MODEL = "model/TSM_subject_noWeight.osim"


def _meta() -> dict:
    return {"model_file": MODEL, "model_sha256": model.sha256_file(data.path(MODEL))}


def test_the_default_is_the_grid_and_the_digests_of_before():
    grid = StrainTablesParams().grid()
    assert grid == strain_tables.Grid()
    assert (grid.plane_elv, grid.shoulder_elv, grid.axial_rot) == ((-20.0, 160.0, 4.0), (0.0, 144.0, 4.0),
                                                                   (-90.0, 98.0, 4.0))
    meta = _meta()
    assert resources.key("strain_tables", meta) == strain_tables.cache_key(meta["model_sha256"], strain_tables.Grid())
    # A stage's recorded parameters are its own, as they were, unless a resource was given others.
    for stage in runner.apply_overrides(registry(), ["strain_tables.grid_step_deg=4"]):
        assert runner.stage_params(stage) == params_dict(stage.params), stage.name
        assert runner.params_digest(stage) == provenance.params_digest(stage.name, params_dict(stage.params))


def test_a_grid_step_is_one_setting_for_every_stage_that_uses_the_tables():
    by_name = {s.name: s for s in runner.apply_overrides(registry(), ["strain_tables.grid_step_deg=20"])}
    coarse = StrainTablesParams(grid_step_deg=20.0)
    assert dict(by_name["strain"].resource_params) == dict(by_name["maps"].resource_params) == {"strain_tables": coarse}
    assert not by_name["kinematics"].resource_params  # it uses no tables
    assert runner.stage_params(by_name["maps"])["@strain_tables"] == {"grid_step_deg": 20.0}
    assert runner.params_digest(by_name["maps"]) != runner.params_digest(maps_stage.STAGE)
    meta = _meta()
    assert resources.key("strain_tables", meta, coarse) != resources.key("strain_tables", meta)
    # The grid's ranges stay; the last node is at or before each range's end.
    grid = coarse.grid()
    assert (grid.plane_elv, grid.shoulder_elv, grid.axial_rot) == ((-20.0, 160.0, 20.0), (0.0, 140.0, 20.0),
                                                                   (-90.0, 90.0, 20.0))
    described = {d["name"]: d for d in runner.describe(registry())}
    assert described["maps"]["resource_params"] == {"strain_tables": {"grid_step_deg": 4.0}, "safety": {"given": []}}


def test_live_mode_takes_the_same_setting_and_records_it_as_offline():
    from pipeline.cli.live import live_settings
    from pipeline.live.engine import LiveStages

    _, stage_params = live_settings(["strain_tables.grid_step_deg=20"])
    assert stage_params.resource("strain_tables") == StrainTablesParams(grid_step_deg=20.0)
    assert stage_params.as_dict()["@strain_tables"] == {"grid_step_deg": 20.0}
    assert not any(k.startswith("@") or k == "strain_tables" for k in LiveStages.default().as_dict())  # as before


@pytest.mark.parametrize("setting, line", [
    ("strain_tables.grid_step_deg=0.1", "option --set strain_tables.grid_step_deg=0.1: 0.1 is not at least 1 "
                                        "(expected 1 to 30)"),
    ("strain_tables.step=2", "option --set strain_tables.step: resource strain_tables has no parameter 'step' "
                             "(parameters: grid_step_deg)"),
])
def test_a_wrong_resource_setting_is_an_option_error(setting, line):
    with pytest.raises(OptionError) as got:
        runner.apply_overrides(registry(), [setting])
    assert str(got.value) == line and got.value.param == setting.partition("=")[0]


def _recording(path, n: int = 30):
    """The maps stage's inputs: poses on the grid's range, an activation and a strain per frame."""
    info = model.info(data.path(MODEL))
    mdl, _ = model.load(data.path(MODEL))
    cs = mdl.getCoordinateSet()
    q = np.tile([cs.get(i).getDefaultValue() for i in range(cs.getSize())], (n, 1))
    rng = np.random.default_rng(3)
    for c, (lo, hi) in zip(strain_tables.GH_COORDINATES, ((0.0, 120.0), (20.0, 120.0), (-40.0, 40.0))):
        q[:, info.coordinates.index(c)] = np.radians(rng.uniform(lo, hi, n))
    t = np.round(np.arange(n) / 100.0 * 1e9).astype(np.int64)
    rc = strain_tables.RC_ELEMENTS
    channels = [
        catalogue.Q.channel(t, q, {"sample_rate_hz": "100"}, names=info.coordinates, units=info.coordinate_units()),
        catalogue.ACTIVATION.channel(t, np.full((n, len(info.muscles)), 0.05), names=info.muscles),
        catalogue.TENDON_STRAIN.channel(t, rng.uniform(0, 4, (n, len(rc))), {"path_model": "repaired"}),
    ]
    meta = {"recording": {"dataset": "test", "trial": "grid", **_meta()}}
    return create(path, channels, meta, Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_a_coarser_grid_gives_coarser_maps_and_says_so_in_the_provenance(tmp_path):
    rec = _recording(tmp_path / "grid.mcap")
    coarse = next(s for s in runner.apply_overrides(registry(), ["strain_tables.grid_step_deg=20", "maps.cadence_hz=0"])
                  if s.name == "maps")
    rec = runner.run_stage(rec, coarse)
    maps = rec.read(catalogue.MAP_STRAIN.topic)
    assert maps.values.shape == (30, len(catalogue.MAP_LAYERS), 10, 8)  # today's grid: 46 x 37
    assert json.loads(maps.attrs["plane_elv_deg"]) == list(np.arange(-20.0, 161.0, 20.0))
    prov = rec.provenance("maps")
    assert prov.params["@strain_tables"] == {"grid_step_deg": 20.0}
    assert prov.inputs["@resource/strain_tables"] == resources.key("strain_tables", _meta(),
                                                                   StrainTablesParams(grid_step_deg=20.0))
    assert runner.staleness(rec, coarse) == ""
    default = maps_stage.STAGE.with_overrides({"cadence_hz": "0"})
    assert runner.staleness(rec, default) == "parameters changed"  # the default grid's maps are others
