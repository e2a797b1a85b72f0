"""Model variants (gemsmpc.models.variants): other uncertainty models on the same f̂, saved
under variants/, loaded with the models, checked to share f̂, and used by the ablation rows
of the controller table."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from gemsmpc.controllers import table
from gemsmpc.models import ModelFileError, load_models, models_hash, save_models, train_models
from gemsmpc.models.variants import parse_variants, train_variants
from models_fixtures import fast_type_config, tiny_dataset


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("variants")
    ds = tiny_dataset(d / "data")
    base = train_models(ds, fast_type_config("energy"))
    small = {k: fast_type_config(k).uncertainty_config for k in ("truth", "wae-paper")}
    variants = train_variants(ds, base, small, seed=0)
    models = replace(base, variants=variants)
    save_models(models, d / "models")
    return ds, models, d / "models"


def test_variants_are_saved_loaded_and_share_fhat(saved):
    _, models, d = saved
    assert (d / "variants" / "truth" / "models.json").is_file()
    m = load_models(d)
    assert m.uncertainty.kind == "energy" and set(m.variants) == {"truth", "wae-paper"}
    v = m.variant("truth")
    assert v.uncertainty.kind == "truth" and m.variant("energy") is m
    for a, b in zip(v.prediction.net.weights, m.prediction.net.weights, strict=True):
        np.testing.assert_array_equal(a, b)
    x = np.array([7.0, 3.0])
    np.testing.assert_array_equal(v.uncertainty.sample(x, 20, seed=3),
                                  models.variants["truth"].uncertainty.sample(x, 20, seed=3))
    assert json.loads((d / "variants" / "truth" / "models.json").read_text())["variant_of"] == {
        "uncertainty": "energy", "seed": 0}


def test_missing_variant_names_the_training_command(saved):
    _, models, _ = saved
    with pytest.raises(ValueError, match=r"no 'wae' variant .*--variants wae"):
        models.variant("wae")


def test_a_variant_with_another_fhat_is_refused(saved, tmp_path):
    ds, models, d = saved
    bad = tmp_path / "m"
    shutil.copytree(d, bad)
    other = train_models(ds, replace(fast_type_config("truth"), seed=5))
    shutil.rmtree(bad / "variants" / "truth")
    save_models(other, bad / "variants" / "truth")
    with pytest.raises(ModelFileError, match="must share f̂"):
        load_models(bad)


def test_a_variant_folder_must_name_its_type(saved, tmp_path):
    _, _, d = saved
    bad = tmp_path / "m"
    shutil.copytree(d, bad)
    (bad / "variants" / "truth").rename(bad / "variants" / "wae")
    with pytest.raises(ModelFileError, match="holds uncertainty type 'truth'"):
        load_models(bad)


def test_the_hash_covers_the_variants(saved, tmp_path):
    _, _, d = saved
    copy = tmp_path / "m"
    shutil.copytree(d, copy)
    h = models_hash(copy)
    shutil.rmtree(copy / "variants")
    assert models_hash(copy) != h


def test_parse_variants_errors():
    assert parse_variants("truth, wae-paper", "energy") == ("truth", "wae-paper")
    for text, msg in (("vae", "unknown uncertainty type 'vae'"), ("energy", "main uncertainty"),
                      ("truth,truth", "listed twice"), (" , ", "at least one")):
        with pytest.raises(ValueError, match=msg):
            parse_variants(text, "energy")


def test_ablation_rows_run_on_their_variant(saved):
    from gemsmpc.plant.engine_plant import VirtualEnginePlant
    from tinymodels import tiny_models

    # wiring only: the tiny controller models (an f̂ that trims) with the saved truth decoder
    base = tiny_models()
    truth = saved[1].variants["truth"].uncertainty
    models = replace(base, variants={"truth": replace(base, uncertainty=truth)})
    plant = VirtualEnginePlant()
    for name in ("pc-truth", "gem-truth", "gem-energy-kernel-truth"):
        e = table.entry(name)
        assert e.variant == "truth" and not e.paper
        ctrl = table.build_controller(name, plant, models)
        assert ctrl.models.uncertainty.kind == "truth"
        assert ctrl.config.mmd_kernel == ("energy" if "energy" in name else "gaussian")
    # the energy-kernel row on the models' own uncertainty model
    e = table.entry("gem-energy-kernel")
    assert e.variant is None and e.ablation and "gem-energy-kernel" in table.ABLATION
    ctrl = table.build_controller("gem-energy-kernel", plant, models)
    assert ctrl.config.mmd_kernel == "energy" and ctrl.models is models
    # the rows' old names (before `energy` was also an uncertainty model) are aliases for one
    # release, with a warning
    for old, new in (("gem-energy", "gem-energy-kernel"),
                     ("gem-energy-truth", "gem-energy-kernel-truth")):
        with pytest.warns(FutureWarning, match=f"{old!r} is deprecated, use {new!r}"):
            assert table.entry(old) is table.entry(new)
        assert old not in table.NAMES and old not in table.ABLATION
    with pytest.raises(ValueError, match="no 'truth' variant"):
        table.build_controller("gem-truth", plant, replace(models, variants={}))


def test_paper_rows_run_the_papers_formulation_on_the_literal_wae(saved):
    from gemsmpc.plant.engine_plant import VirtualEnginePlant
    from tinymodels import tiny_models

    # wiring only: the tiny controller models (an f̂ that trims) with the saved energy
    # decoder as their own uncertainty model and the saved literal WAE as the variant
    base = replace(tiny_models(), uncertainty=saved[1].uncertainty)
    wae = saved[1].variants["wae-paper"].uncertainty
    assert (base.uncertainty.kind, wae.kind) == ("energy", "wae-paper")
    models = replace(base, variants={"wae-paper": replace(base, uncertainty=wae)})
    plant = VirtualEnginePlant()
    for name in ("pc-paper", "gem-paper"):
        e = table.entry(name)
        assert e.variant == "wae-paper" and e.ablation and not e.paper
        assert name in table.ABLATION and name not in table.OCP
        # the row's defining options win over "*"; the user's other options still apply
        cfg = {"*": {"pce_estimator": "cubature", "mmd_bandwidth": 2.0}}
        ctrl = table.build_controller(name, plant, models, cfg)
        assert ctrl.models.uncertainty.kind == "wae-paper"
        c = ctrl.config
        assert (c.pce_estimator, c.input_saturation, c.covariance_jitter) == ("paper", 0.0, 0.0)
        assert c.mmd_bandwidth == 2.0
        # the same through make_controller (the benchmark's constructor)
        assert table.make_controller(name, models).config.pce_estimator == "paper"
    with pytest.raises(ValueError, match="gem-paper.*defined by pce_estimator = 'paper'"):
        table.check_config({"gem-paper": {"pce_estimator": "cubature"}}, ["gem-paper"])
    with pytest.raises(ValueError, match="no 'wae-paper' variant"):
        table.build_controller("pc-paper", plant, replace(models, variants={}))


def test_variants_trained_beside_the_main_model_on_two_processes_are_the_same(saved,
                                                                              monkeypatch):
    """train_models(variants=..., workers=2): the main model and the variants in spawned
    processes (models/parallel.py), bitwise the models of one after the other in this
    process (the saved fixture: train_models, then train_variants). The workers are spawned
    with one BLAS/OpenMP thread in their environment while this process's BLAS runs on all
    cores: what a Dask nanny started earlier in the process leaves behind (CI caught the
    main model one bit apart so, before trainings ran on one BLAS thread everywhere)."""
    ds, models, _ = saved
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(k, "1")
    small = {k: fast_type_config(k).uncertainty_config for k in ("truth", "wae-paper")}
    both = train_models(ds, fast_type_config("energy"), variants=small, workers=2)
    assert set(both.variants) == {"truth", "wae-paper"}
    x = np.array([[7.0, 3.0], [3.0, 2.3], [11.0, 3.8]])
    for got, want in [(both, models), *((both.variants[k], models.variants[k])
                                        for k in small)]:
        assert got.uncertainty.kind == want.uncertainty.kind
        for xi in x:  # the same weights: the same draws, bit for bit
            np.testing.assert_array_equal(got.uncertainty.sample(xi, 50, seed=3),
                                          want.uncertainty.sample(xi, 50, seed=3))
    t = both.info["training"]["timings"]
    assert set(t["variants_s"]) == set(small) and t["uncertainty_and_variants_s"] > 0


def test_every_training_runs_on_one_blas_thread(saved, monkeypatch):
    """parallel._train_one: a training's numpy BLAS runs on one thread, whatever this
    process's BLAS uses outside it (so the models do not depend on the thread count)."""
    from gemsmpc.models import parallel, training
    from threadpoolctl import threadpool_info, threadpool_limits

    seen = []

    def probe(*args, **kwargs):
        seen.append({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
        return object(), {}

    monkeypatch.setattr(training, "train_uncertainty", probe)
    ds, models, _ = saved
    with threadpool_limits(limits=2, user_api="blas"):
        jobs = {"energy": None, "truth": None}
        out = parallel.train_uncertainties(ds, models.prediction, jobs, 0, models.system)
        after = {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    assert list(out) == ["energy", "truth"] and seen == [{1}, {1}]
    assert after == {2}  # and restored after each


def test_the_main_type_as_a_variant_is_refused_before_training(saved):
    ds, _, _ = saved
    with pytest.raises(ValueError, match="'energy' is the main uncertainty model already"):
        train_models(ds, fast_type_config("energy"), variants=["energy"])
