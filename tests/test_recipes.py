"""Every recipe under recipes/ runs end to end at its tiny size (on the test store), resumes, and
reports; recipe files with mistakes are refused with the file and the field named."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from lopr_models.recipes import RecipeError, load_recipe, run_recipe
from lopr_models.recipes.spec import expand

REPO = Path(__file__).resolve().parents[1]
RECIPES = sorted((REPO / "recipes").glob("*.json"))


def test_every_recipe_file_loads_at_every_size():
    assert {p.stem for p in RECIPES} >= {"lopr_vs_fixed_frame", "conditioning_ablation"}
    for p in RECIPES:
        raw = json.loads(p.read_text())
        for size in ["full", *raw.get("sizes", {})]:
            r = load_recipe(p, size)
            assert r["name"] == p.stem and r["documents"], p
            for doc in r["documents"]:
                assert (REPO / doc.split("#")[0]).is_file(), (p, doc)


@pytest.fixture(scope="module")
def lopr_recipe_run(synth_store, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("recipe") / "lopr"
    run_recipe(REPO / "recipes" / "lopr_vs_fixed_frame.json", out, size="tiny", stores={"store": synth_store},
               jobs=0, say=lambda m: None)
    return out


def _check_report(out: Path, models: set[str]) -> None:
    md = (out / "results.md").read_text()
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert models <= {r["model"] for r in rows if r["kind"] == "is_best_of_k"}
    assert any(r["kind"] == "paired" for r in rows) and "Paired differences" in md
    summary = json.loads((out / "summary.json").read_text())
    assert all(s.get("output") is not None for s in summary["stages"].values())


def test_lopr_recipe_tiny_runs_resumes_and_publishes(lopr_recipe_run, synth_store, tmp_path):
    out = lopr_recipe_run
    _check_report(out, {"lopr", "lopr_deterministic", "vaegan_fixed_frame", "fixed_frame"})
    assert "## Reconstruction" in (out / "results.md").read_text()
    assert (out / "lopr" / "run" / "checkpoints" / "latest").is_file()
    said = []
    run_recipe(REPO / "recipes" / "lopr_vs_fixed_frame.json", out, size="tiny", stores={"store": synth_store},
               publish=tmp_path / "pub", say=said.append)
    assert sum("done earlier" in m for m in said) == 7 and not any("started" in m for m in said)
    assert {f.name for f in (tmp_path / "pub").iterdir()} == {"results.md", "results.csv", "summary.json"}
    (out / "lopr" / "stage.json").unlink()            # as if killed after its last checkpoint
    said.clear()
    run_recipe(REPO / "recipes" / "lopr_vs_fixed_frame.json", out, size="tiny", stores={"store": synth_store},
               only=["lopr"], jobs=0, say=said.append)
    assert "lopr: started (train_lopr)" in said
    assert json.loads((out / "lopr" / "stage.json").read_text())["attempts"] == 2
    assert "| lopr | train_lopr |" in (md := (out / "results.md").read_text()) and "the last of 2 attempts" in md


def _tiny_reusing_the_lopr_recipe(name: str, out: Path, lopr_recipe_run: Path, store: Path) -> dict:
    """Recipe ``name`` at its tiny size on ``store``, taking the LOPR recipe's stages from its tiny run."""
    return run_recipe(REPO / "recipes" / f"{name}.json", out, size="tiny", stores={"store": store},
                      reuse={"lopr_vs_fixed_frame": str(lopr_recipe_run)}, jobs=0, say=lambda m: None)


@pytest.mark.slow          # 18 s: six conditioned tiny LOPR runs
def test_conditioning_ablation_tiny_reuses_the_lopr_recipes_vaegan(lopr_recipe_run, synth_store, tmp_path):
    out = tmp_path / "ablation"
    summary = _tiny_reusing_the_lopr_recipe("conditioning_ablation", out, lopr_recipe_run, synth_store)
    assert summary["stages"]["vaegan"]["kind"] == "reused"
    _check_report(out, {"lopr", "+trajectory", "+maps", "+cameras", "+trajectory +maps +cameras", "fixed_frame"})
    stage2 = json.loads((out / "cameras" / "config.json").read_text())["train"]
    assert stage2["freeze_conditioning"] and stage2["init_conditioning"] == str(out / "cameras_det" / "run")


def test_ego_warp_recipe_tiny_reuses_the_lopr_recipes_store_and_model(lopr_recipe_run, synth_store, tmp_path):
    out = tmp_path / "warps"
    summary = _tiny_reusing_the_lopr_recipe("ego_warp_baselines", out, lopr_recipe_run, synth_store)
    assert summary["stages"]["lopr"]["kind"] == "reused"
    _check_report(out, {"fixed_frame", "ego_warp_cv", "ego_warp_plan", "lopr"})


@pytest.mark.slow       # ~33 s: every baseline's tiny training; each baseline's engine steps stay in the default suite
def test_table2_tiny_trains_every_baseline_and_writes_one_row_per_model(lopr_recipe_run, synth_store, tmp_path):
    """The Table 2 recipe at its tiny size: every learned baseline through a train_baseline stage, LOPR's
    stages taken from the LOPR recipe's tiny run, one table with a row per model and its paired columns."""
    taken = {n: json.loads((lopr_recipe_run / n / "stage.json").read_text())["output"]
             for n in ("vaegan", "latents", "lopr", "lopr_deterministic")}
    out, pub = tmp_path / "t2", tmp_path / "docs" / "table2"
    run_recipe(REPO / "recipes" / "table2.json", out, size="tiny", stores={"store": synth_store, **taken}, jobs=0,
               publish=pub, say=lambda m: None)
    recipe = load_recipe(REPO / "recipes" / "table2.json", "tiny")
    learned = [n for n, st in recipe["stages"].items() if st["kind"] in ("train_baseline", "train_lopr")]
    assert {"simvp", "predrnn_v2", "prednet", "e3d_lstm", "taaconvlstm", "occworld_2d", "lopr"} <= set(learned)
    rows = {r["model"]: r for r in csv.DictReader(open(out / "table2.csv"))}
    assert set(rows) == set(recipe["stages"]["eval"]["models"])
    for n in learned:
        r = rows[n]
        assert float(r["params_m"]) > 0 and r["batch"] == "2" and r["d_ref_15_n"] == "2", (n, r)
        assert (n == "lopr") == (r["d_against_15"] == ""), (n, r)
        if n not in taken:
            trained = json.loads((out / n / "train_summary.json").read_text())
            assert trained["step"] == 2 and r["train_steps"] == "2" and float(r["sec_per_step"]) > 0
    assert rows["occworld_2d"]["stochastic"] == "True" and rows["occworld_2d"]["K"] == "2"
    md = (pub.parent / "table2.md").read_text()           # published beside the results folder
    assert md.count("\n| ") == len(rows) + 1 and "against fixed_frame: better by more than 3 paired SE" in md
    assert (pub / "results.md").is_file()


@pytest.mark.slow       # ~40 s (+ the shared Table 2 tiny run): two evaluations of five models, three with a denoiser chain
def test_diffusion_recipe_tiny_refines_lopr_and_reports_temporal_consistency(lopr_recipe_run, synth_store, tmp_path):
    """The diffusion-decoder recipe at its tiny size on Table 2's stages (given): a train_diffusion stage,
    model specs with stage references in their options (@lopr::diffusion=@diffusion&...), one table
    over two evaluations, the refined rows charged with the decoder's training and a TC column."""
    pytest.importorskip("diffusers")
    taken = {f"table2.{n}": json.loads((lopr_recipe_run / n / "stage.json").read_text())["output"]
             for n in ("vaegan", "latents", "lopr")}
    out = tmp_path / "dd"
    run_recipe(REPO / "recipes" / "diffusion_decoder.json", out, size="tiny",
               stores={"table2.store": synth_store, **taken}, jobs=0, say=lambda m: None)
    assert json.loads((out / "diffusion" / "train_summary.json").read_text())["step"] == 2
    rows = {r["model"]: r for r in csv.DictReader(open(out / "diffusion_decoder.csv"))}
    recipe = load_recipe(REPO / "recipes" / "diffusion_decoder.json", "tiny")
    assert set(rows) == set(recipe["stages"]["eval_15"]["models"])
    for name in ("lopr+ddpm_all", "lopr+ddim_5"):
        r = rows[name]
        assert r["train_steps"] == "2" and r["batch"] == "2" and r["K"] == "2", r    # the decoder's budget
        assert float(r["tc_4"]) > 0 and float(r["tc_true_4"]) > 0 and r["d_against_4_n"] == "2"
        assert float(r["is_8"]) > 0                                    # the second evaluation's horizon
    assert rows["lopr"]["train_steps"] == "2" and rows["fixed_frame"]["train_steps"] == ""
    md = (out / "diffusion_decoder.md").read_text()
    assert "TC 5→4 (truth)" in md and "TC 5→8 (truth)" in md and md.count("\n| ") == len(rows) + 1
    paired = json.loads((out / "eval_15" / "paired.json").read_text())
    assert {"a": "lopr+ddim_5", "b": "lopr+ddpm_all"}.items() <= next(
        p for p in paired if p["a"] == "lopr+ddim_5" and p["b"] == "lopr+ddpm_all").items()


def test_stage_references_inside_model_specs():
    from lopr_models.recipes.spec import _rename_refs, refs, resolve

    spec = "@lopr::diffusion=@dec/run&sampler=ddim&steps=5"
    assert refs(spec) == {"lopr", "dec"} and refs("fixed_frame") == set() and refs("a@b") == set()
    assert resolve(spec, {"lopr": "/r/lopr", "dec": "/r/d"}) == "/r/lopr::diffusion=/r/d/run&sampler=ddim&steps=5"
    assert resolve("@store", {"store": 3}) == 3 and resolve("@s/x.zarr", {"s": "/o"}) == "/o/x.zarr"
    assert _rename_refs(spec, "t2.") == "@t2.lopr::diffusion=@t2.dec/run&sampler=ddim&steps=5"


def test_ready_stages_start_in_recipe_order(tmp_path):
    """A stage that became ready while the slots were full keeps its place behind an earlier stage."""
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "b.py").write_text("import json, sys; print(json.dumps({'args': sys.argv[1:]}))\n")
    (tmp_path / "recipes").mkdir()
    bench = lambda *a: {"kind": "benchmark", "script": "benchmarks/b.py", "args": list(a)}    # noqa: E731
    r = tmp_path / "recipes" / "order.json"
    r.write_text(json.dumps({"documents": [], "stages": {"first": bench("1"), "after_first": bench("@first/x"),
                                                         "free": bench("2"), "free_too": bench("3")}}))
    said = []
    run_recipe(r, tmp_path / "out", jobs=0, say=said.append)
    started = [m.split(":")[0] for m in said if m.endswith("started (benchmark)")]
    assert started == ["first", "after_first", "free", "free_too"]


def test_synthetic_store_stage_and_recipe_errors(tmp_path):
    r = tmp_path / "r.json"
    r.write_text(json.dumps({"documents": [], "stages": {"store": {
        "kind": "synthetic_store", "synth": {"n_scenes": 1, "seconds": 0.5, "cameras": False, "world_size_m": 400.0}, "build": {"maps": False}}}}))
    s = run_recipe(r, tmp_path / "out", jobs=0, say=lambda m: None)
    from ogmkit.store import validate_store

    assert validate_store(s["stages"]["store"]["output"]) == []
    r.write_text("{\"stages\": {\"a\": {\"kind\": \"train_lopr\", \"data\": \"@nope\"}}}")
    with pytest.raises(RecipeError, match="r.json: stage 'a' names '@nope'"):
        load_recipe(r)
    r.write_text("{\"stages\": {\"a\": {\"kind\": \"bake\"}}}")
    with pytest.raises(RecipeError, match="needs a 'kind'"):
        load_recipe(r)
    r.write_text("{\"stages\": ")
    with pytest.raises(RecipeError, match="r.json: not JSON"):
        load_recipe(r)
    with pytest.raises(RecipeError, match="no size 'huge'"):
        load_recipe(REPO / "recipes" / "lopr_vs_fixed_frame.json", "huge")


#: benchmark recipes whose tiny run takes over 10 s: run with -m slow (their files still load above)
SLOW_TINY = ("lopr_speed", "training_speed", "diffusion_speed")


@pytest.mark.parametrize("name", [pytest.param(p.stem, marks=pytest.mark.slow) if p.stem in SLOW_TINY else p.stem
                                  for p in RECIPES if p.stem not in ("lopr_vs_fixed_frame", "conditioning_ablation",
                                                                     "ego_warp_baselines", "table2",
                                                                     "diffusion_decoder", "lopr_ego_frame",
                                                                     "lopr_residual", "lopr_residual_gate", "lopr_sample_spread",
                                                                     "lopr_ego_modalities", "lopr_motion",
                                                                     "lopr_motion_confirm", "lopr_map_fill",
                                                                     "lopr_map_fill_confirm", "lopr_downtown",
                                                                     "lopr_downtown_confirm")])
def test_recipe_runs_at_tiny_size(name, synth_store, tmp_path):
    recipe = load_recipe(REPO / "recipes" / f"{name}.json", "tiny")
    stores = {"store": synth_store} if "store" in recipe["stages"] else {}
    jobs = 2 if name == "model_sizes" else 0     # one recipe through the process pool (spawned stage processes)
    summary = run_recipe(REPO / "recipes" / f"{name}.json", tmp_path / name, size="tiny", stores=stores, jobs=jobs,
                         say=lambda m: None)
    assert all(s.get("output") is not None for s in summary["stages"].values())
    assert (tmp_path / name / "results.md").read_text().startswith("# ")
    assert list(csv.DictReader(open(tmp_path / name / "results.csv")))


@pytest.mark.slow       # three tiny LOPR trainings with online encoding and one evaluation of seven models
def test_ego_frame_recipe_tiny_trains_the_variants_and_pairs_them(lopr_recipe_run, synth_store, tmp_path):
    """The issue-22 probe at its tiny size on Table 2's stages (given): LOPR trained online in its own
    ego frame and in the last observed ego frame (both motions), evaluated beside the ego warps."""
    taken = {f"table2.{n}": json.loads((lopr_recipe_run / n / "stage.json").read_text())["output"]
             for n in ("vaegan", "latents", "lopr")}
    out = tmp_path / "ego"
    run_recipe(REPO / "recipes" / "lopr_ego_frame.json", out, size="tiny",
               stores={"table2.store": synth_store, **taken}, jobs=0, say=lambda m: None)
    from lopr_models import checkpoint as CK

    for name, frame in (("lopr_online", "none"), ("lopr_ego_cv", "constant_velocity"), ("lopr_ego_plan", "planned")):
        ck = CK.resolve_checkpoint(out / name / "run")
        assert CK.load_checkpoint(ck).config.ego_frame == frame
    rows = {r["model"]: r for r in csv.DictReader(open(out / "lopr_ego_frame.csv"))}
    assert {"fixed_frame", "ego_warp_cv", "ego_warp_plan", "lopr", "lopr_online", "lopr_ego_cv", "lopr_ego_plan"} <= set(rows)
    assert float(rows["lopr_ego_cv"]["is_4"]) > 0 and rows["lopr_ego_cv"]["train_steps"] == "2"


@pytest.mark.slow       # two tiny LOPR trainings, a store and two evaluations of ten and eight models
def test_residual_recipe_tiny_decodes_the_change_and_fills_from_the_own_frame_lopr(lopr_recipe_run, synth_store,
                                                                                   tmp_path):
    """The issue-22 second probe at its tiny size on Table 2's stages (given) and lopr_ego_frame's (run)."""
    taken = {f"table2.{n}": json.loads((lopr_recipe_run / n / "stage.json").read_text())["output"]
             for n in ("vaegan", "latents", "lopr")}
    out = tmp_path / "residual"
    run_recipe(REPO / "recipes" / "lopr_residual.json", out, size="tiny",
               stores={"table2.store": synth_store, "lopr_ego_frame.table2.store": synth_store, **taken,
                       **{f"lopr_ego_frame.table2.{n}": p for n, p in
                          ((k.split(".")[1], v) for k, v in taken.items())}},
               jobs=0, say=lambda m: None)
    rows = {r["model"]: r for r in csv.DictReader(open(out / "lopr_residual.csv"))}
    assert {"ego_warp_cv_fill", "lopr_ego_cv_res_fill", "lopr_ego_plan_res_fill", "lopr_det_ego_cv_res_fill"} <= set(rows)
    assert float(rows["lopr_ego_cv_res_fill"]["is_4"]) > 0
    assert "eval_heldout" in (out / "results.md").read_text()


def test_a_stage_reached_through_two_recipes_is_one_stage():
    from lopr_models.recipes.spec import expand

    stages = expand(load_recipe(REPO / "recipes" / "lopr_residual.json"), {})
    assert not any(n.startswith("lopr_ego_frame.table2.") for n in stages)      # not built a second time
    assert stages["lopr_ego_frame.store"] == {"kind": "_alias", "of": "table2.store"}
    assert stages["lopr_ego_frame.lopr_ego_cv"]["vaegan"] == "@lopr_ego_frame.vaegan"
    assert stages["lopr_ego_frame.vaegan"]["of"] == "table2.vaegan" and stages["vaegan"]["of"] == "table2.vaegan"


def test_an_evaluate_stage_reads_split_all_as_every_scene(synth_store, tmp_path):
    from lopr_models.recipes.stages import _evaluate

    st = {"data": str(synth_store), "split": "all", "models": {"fixed_frame": "fixed_frame"}, "horizons": [2],
          "samples": 1, "max_sequences": 1, "speed_runs": 1}
    out = _evaluate(st, tmp_path)
    assert out["table"]["fixed_frame"]["2"]["n"] == 1           # (a split named "all" does not exist)
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["name"] == "fixed_frame"


def test_a_failed_stage_is_said_at_once_and_no_stage_starts_after_it(tmp_path):
    """A stage's error used to surface only when every running stage had finished (an hour of
    training later); it is said the moment it happens, no new stage starts, the running one finishes
    and stays done, and the run then raises the stage's error."""
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "fail.py").write_text("import sys; sys.exit(3)\n")
    (tmp_path / "benchmarks" / "slow.py").write_text(
        "import json, sys, time, pathlib\n"
        "flag = pathlib.Path(sys.argv[-1])\n"
        "for _ in range(600):\n"
        "    if flag.exists(): break\n"
        "    time.sleep(0.05)\n"
        "print(json.dumps({'waited': flag.exists()}))\n")
    (tmp_path / "recipes").mkdir()
    flag = tmp_path / "failure_was_said"
    r = tmp_path / "recipes" / "fail.json"
    r.write_text(json.dumps({"documents": [], "stages": {
        "slow": {"kind": "benchmark", "script": "benchmarks/slow.py", "args": [str(flag)]},
        "broken": {"kind": "benchmark", "script": "benchmarks/fail.py"},
        "later": {"kind": "benchmark", "script": "benchmarks/slow.py", "args": ["@broken/x"]}}}))
    said = []

    def say(m):
        said.append(m)
        if m.startswith("broken: failed"):
            flag.write_text("")                 # lets the slow stage end: it ends only after this line

    with pytest.raises(RuntimeError, match="fail.py failed \\(exit 3\\)"):
        run_recipe(r, tmp_path / "out", jobs=2, say=say)
    failure = next(m for m in said if m.startswith("broken: failed"))
    assert "waiting for slow to finish" in failure
    assert said.index(failure) < said.index(next(m for m in said if m.startswith("slow: done")))
    assert not any(m.startswith("later") for m in said)
    assert json.loads((tmp_path / "out" / "slow" / "stage.json").read_text())["output"]["waited"] is True


@pytest.mark.slow       # ~30 s: seven evaluations; the default suite keeps the cheaper issue-22 recipe runs
def test_the_gate_recipe_tiny_scores_each_change_threshold_against_the_warp(synth_store, tmp_path):
    """The issue-22 third probe at its tiny size: an (untrained) ego-frame LOPR stands in for
    lopr_ego_frame's, decoded as a change with each threshold, paired with the warp."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)
    ck = {frame: save_checkpoint(create_model("lopr_tiny", ego_frame=frame), tmp_path / frame)
          for frame in ("none", "constant_velocity", "planned")}
    out = tmp_path / "gate"
    run_recipe(REPO / "recipes" / "lopr_residual_gate.json", out, size="tiny",
               stores={"table2.store": synth_store, "table2.lopr": ck["none"], "lopr_residual.heldout_store": synth_store,
                       "lopr_ego_frame.lopr_ego_cv": ck["constant_velocity"],
                       "lopr_ego_frame.lopr_ego_plan": ck["planned"]}, jobs=0, say=lambda m: None)
    paired = {(p["a"], p["b"]) for s in ("eval_gate_low", "eval_gate_high", "eval_gate_chosen", "eval_gate_heldout",
                                         "eval_gate_fill_heldout")
              for p in json.loads((out / s / "paired.json").read_text())}
    assert paired == {(f"res_t{t}", "ego_warp_cv") for t in ("0", "0.1", "0.2", "0.4")} | {
        ("plan_res_t0.4", "ego_warp_plan"), ("res_t0.4_fill", "ego_warp_cv_fill")}
    assert "Paired differences" in (out / "results.md").read_text()


def test_every_model_option_in_a_recipe_parses():
    """The options of every model spec in every recipe (``@stage::decode=...::temperature=3``) are
    ones the spec table knows, with valid values: a typo fails here, not an hour into a run."""
    from lopr_models.checkpoint import spec_option_chain
    from lopr_models.spec_options import spec_option

    seen = set()
    for p in RECIPES:
        for st in load_recipe(p)["stages"].values():
            for spec in (st.get("models") or {}).values() if st["kind"] == "evaluate" else ():
                for base, opts in spec_option_chain(spec):
                    if "diffusion=" in opts:           # needs the trained decoder's file
                        continue
                    spec_option(spec, opts).parse(opts)
                    seen.add(opts.partition("=")[0])
    assert {"decode", "temperature"} <= seen


@pytest.mark.slow
def test_the_sample_spread_recipe_tiny_pairs_each_temperature_with_the_deterministic_lopr(synth_store, tmp_path):
    """Issue 22 at its tiny size: (untrained) stochastic and deterministic ego-frame LOPRs stand in
    for lopr_ego_frame's and lopr_residual's; each prior temperature is paired with the deterministic row
    (25 s: five evaluations; test_every_model_option_in_a_recipe_parses checks its specs by default)."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)
    ck = {det: save_checkpoint(create_model("lopr_tiny", ego_frame="constant_velocity", stochastic=not det),
                               tmp_path / f"det{det}") for det in (False, True)}
    out = tmp_path / "spread"
    run_recipe(REPO / "recipes" / "lopr_sample_spread.json", out, size="tiny",
               stores={"table2.store": synth_store, "lopr_residual.heldout_store": synth_store,
                       "lopr_ego_frame.lopr_ego_cv": ck[False], "lopr_residual.lopr_det_ego_cv": ck[True]},
               jobs=0, say=lambda m: None)
    paired = {(p["a"], p["b"]) for s in ("eval_spread_low", "eval_spread_high", "eval_spread_chosen", "eval_spread_heldout",
                                         "eval_spread_further", "eval_spread_further_heldout")
              for p in json.loads((out / s / "paired.json").read_text())}
    assert paired == {("tau1", "det"), ("tau1.5", "det"), ("tau1.5", "tau1"), ("tau2", "det"), ("tau3", "det"),
                      ("tau3", "ego_warp_cv"), ("tau3", "tau1"), ("det", "ego_warp_cv"), ("tau5", "ego_warp_cv"),
                      ("tau3_t0.6", "ego_warp_cv"), ("tau5", "det"), ("tau3_t0.6", "det")}
    labels = {r["name"] for r in json.loads((out / "eval_spread_high" / "results.json").read_text())["results"]}
    assert labels == {"det", "tau2", "tau3"}


@pytest.mark.slow       # ~22 s: a conditioned tiny LOPR training and two evaluations (lopr_motion's slow test reuses it)
def test_the_modalities_recipe_tiny_trains_an_ego_frame_lopr_on_every_modality(synth_store, vaegan_ckpt, tmp_path):
    """Issue 22's all-modality row at its tiny size: the test store (cameras and maps) stands in for
    the camera stores, an untrained planned ego-frame LOPR for lopr_ego_frame's."""
    import torch
    from lopr_models import create_model, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    plan = save_checkpoint(create_model("lopr_tiny", ego_frame="planned"), tmp_path / "plan")
    out = tmp_path / "modalities"
    run_recipe(REPO / "recipes" / "lopr_ego_modalities.json", out, size="tiny",
               stores={"table2.store": synth_store, "table2.vaegan": vaegan_ckpt, "camera_store": synth_store,
                       "heldout_camera_store": synth_store, "lopr_ego_frame.lopr_ego_plan": plan},
               jobs=0, say=lambda m: None)
    model = load_checkpoint(json.loads((out / "lopr_ego_all" / "stage.json").read_text())["output"])
    assert model.config.ego_frame == "planned" and set(model.config.conditioning.modalities) == {
        "map", "trajectory", "cameras"}
    paired = {(p["a"], p["b"]) for s in ("eval_modalities", "eval_modalities_heldout")
              for p in json.loads((out / s / "paired.json").read_text())}
    assert paired == {("all", "plan"), ("all", "ego_warp_plan"), ("plan", "ego_warp_plan")}


def test_the_motion_recipe_builds_every_model_of_issue_22_from_an_empty_folder():
    """lopr_motion.json reuses no finished run: expanded without --from, it trains the VAE-GAN, the
    paper's LOPR and every ego-frame LOPR itself, and builds its stores."""
    from lopr_models.recipes.spec import expand

    stages = expand(load_recipe(REPO / "recipes" / "lopr_motion.json"), {})
    kinds = {n: s["kind"] for n, s in stages.items()}
    assert "_done" not in kinds.values()
    assert {n for n, k in kinds.items() if k in ("train_vaegan", "train_lopr")} == {
        "table2.vaegan", "table2.lopr", "lopr_ego_frame.lopr_ego_cv", "lopr_ego_frame.lopr_ego_plan",
        "lopr_residual.lopr_det_ego_cv", "lopr_ego_modalities.lopr_ego_all"}
    assert {n for n, k in kinds.items() if k == "synthetic_store"} == {
        "table2.store", "lopr_ego_modalities.camera_store", "lopr_ego_modalities.heldout_camera_store"}


@pytest.mark.slow
def test_the_motion_recipe_tiny_scores_the_issue_table(synth_store, vaegan_ckpt, tmp_path):
    """lopr_motion.json at its tiny size, its trained models given (untrained tiny LOPRs); 40 s: its
    evaluations are those of the other issue-22 recipes' tiny tests, and two speed benchmarks."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)

    def tiny(name, **kw):
        return save_checkpoint(create_model("lopr_tiny", **kw), tmp_path / name)

    out = tmp_path / "motion"
    run_recipe(REPO / "recipes" / "lopr_motion.json", out, size="tiny",
               stores={"table2.store": synth_store, "table2.lopr": tiny("lopr"),
                       "lopr_ego_frame.lopr_ego_cv": tiny("cv", ego_frame="constant_velocity"),
                       "lopr_ego_frame.lopr_ego_plan": tiny("plan", ego_frame="planned"),
                       "lopr_residual.lopr_det_ego_cv": tiny("det", ego_frame="constant_velocity", stochastic=False),
                       "lopr_ego_modalities.camera_store": synth_store,
                       "lopr_ego_modalities.heldout_camera_store": synth_store,
                       "lopr_ego_modalities.lopr_ego_all": tiny("all", ego_frame="planned")},
               jobs=0, say=lambda m: None)
    paired = {s: {(p["a"], p["b"]) for p in json.loads((out / s / "paired.json").read_text())}
              for s in ("eval_cv", "eval_plan", "eval_fill", "eval_cv_heldout", "eval_plan_heldout")}
    assert all(paired[s] == paired[f"{s}_heldout"] for s in ("eval_cv", "eval_plan"))
    assert ("lopr_ego_cv_fill", "ego_warp_cv_fill") in paired["eval_fill"]
    assert {("lopr_ego_cv", "ego_warp_cv"), ("lopr_ego_cv", "lopr_det_ego_cv"), ("lopr_det_ego_cv", "fixed_frame"),
            ("lopr_ego_cv", "lopr")} <= paired["eval_cv"]
    assert {("lopr_ego_plan", "ego_warp_plan"), ("lopr_ego_all", "lopr_ego_plan")} <= paired["eval_plan"]
    speed = json.loads((out / "speed_ego_cv" / "stage.json").read_text())["output"]
    assert speed["threshold"] == 0.4 and speed["temperature"] == 5 and speed["stochastic_hz"] > 0


@pytest.mark.slow
def test_the_motion_confirmation_tiny_pairs_the_ego_frame_loprs_with_their_warps(synth_store, tmp_path):
    """lopr_motion_confirm.json at its tiny size, lopr_motion's three ego-frame LOPRs given (untrained tiny
    ones): it builds its own store of the fresh seed and pairs each LOPR with its warp."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)

    def tiny(name, **kw):
        return save_checkpoint(create_model("lopr_tiny", **kw), tmp_path / name)

    out = tmp_path / "confirm"
    run_recipe(REPO / "recipes" / "lopr_motion_confirm.json", out, size="tiny",
               stores={"lopr_ego_frame.lopr_ego_cv": tiny("cv", ego_frame="constant_velocity"),
                       "lopr_ego_frame.lopr_ego_plan": tiny("plan", ego_frame="planned"),
                       "lopr_residual.lopr_det_ego_cv": tiny("det", ego_frame="constant_velocity", stochastic=False)},
               jobs=0, say=lambda m: None)
    paired = {s: {(p["a"], p["b"]) for p in json.loads((out / s / "paired.json").read_text())}
              for s in ("eval_cv", "eval_plan")}
    assert {("lopr_ego_cv", "ego_warp_cv"), ("lopr_ego_cv", "lopr_det_ego_cv")} <= paired["eval_cv"]
    assert ("lopr_ego_plan", "ego_warp_plan") in paired["eval_plan"]
    store = json.loads((out / "confirm_store" / "stage.json").read_text())["output"]
    assert "confirm_store" in str(store)


@pytest.mark.slow       # ~20 s: two tiny inpainter trainings and two evaluations of six models
def test_the_map_fill_recipe_tiny_fills_the_trajectory_only_lopr_blind_and_the_all_modality_one_from_the_map(
        synth_store, tmp_path):
    """lopr_map_fill.json at its tiny size, lopr_motion's ego-frame LOPRs given (untrained tiny ones): it
    trains both inpainters on the store and pairs the filled rows."""
    import torch
    from lopr_models import create_model, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    plan = save_checkpoint(create_model("lopr_tiny", ego_frame="planned"), tmp_path / "plan")
    out = tmp_path / "map_fill"
    run_recipe(REPO / "recipes" / "lopr_map_fill.json", out, size="tiny",
               stores={"table2.store": synth_store, "lopr_ego_frame.lopr_ego_plan": plan,
                       "lopr_ego_modalities.lopr_ego_all": plan, "lopr_ego_modalities.camera_store": synth_store,
                       "lopr_ego_modalities.heldout_camera_store": synth_store}, jobs=0, say=lambda m: None)
    fills = {n: load_checkpoint(json.loads((out / n / "stage.json").read_text())["output"])
             for n in ("map_fill", "map_fill_blind")}
    assert fills["map_fill"].config.use_map and not fills["map_fill_blind"].config.use_map
    paired = {s: {(p["a"], p["b"]) for p in json.loads((out / s / "paired.json").read_text())}
              for s in ("eval_map_fill", "eval_map_fill_heldout")}
    assert paired["eval_map_fill"] == paired["eval_map_fill_heldout"]
    assert {("all_fill_map", "plan_fill_blind"), ("plan_fill_map", "plan_fill_blind"),
            ("warp_fill_map", "warp_fill_blind")} <= paired["eval_map_fill"]


@pytest.mark.slow       # ~15 s: two evaluations of five models
def test_the_map_fill_confirmation_tiny_pairs_the_two_fills_on_the_fresh_seed(synth_store, tmp_path):
    """lopr_map_fill_confirm.json at its tiny size: untrained tiny inpainters and LOPR given, the test
    store standing in for seed 13's."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)
    given = {"lopr_ego_frame.lopr_ego_plan": save_checkpoint(create_model("lopr_tiny", ego_frame="planned"),
                                                             tmp_path / "plan"),
             "lopr_map_fill.map_fill": save_checkpoint(create_model("map_fill_tiny"), tmp_path / "fill"),
             "lopr_map_fill.map_fill_blind": save_checkpoint(create_model("map_fill_blind_tiny"), tmp_path / "blind"),
             "table2.lopr": save_checkpoint(create_model("lopr_tiny"), tmp_path / "lopr"),
             "lopr_motion_confirm.confirm_store": synth_store}
    out = tmp_path / "map_fill_confirm"
    run_recipe(REPO / "recipes" / "lopr_map_fill_confirm.json", out, size="tiny", stores=given, jobs=0,
               say=lambda m: None)
    paired = {(p["a"], p["b"]) for s in ("eval_15", "eval_30") for p in json.loads((out / s / "paired.json").read_text())}
    assert {("plan_fill_map", "plan_fill_blind"), ("warp_fill_map", "warp_fill_blind"),
            ("warp_fill_blind", "warp_fill_lopr")} <= paired
    assert all("sem_scene" in p for p in json.loads((out / "eval_15" / "paired.json").read_text()))


@pytest.mark.slow       # ~70 s: two tiny stores with cameras, five tiny trainings, three evaluations
def test_the_downtown_recipe_tiny_builds_its_own_stores_and_pairs_the_map_fill_with_the_blind_one(tmp_path):
    """lopr_downtown.json at its tiny size from an empty folder: its stores are of the downtown world
    (nothing is taken from another recipe), and every evaluation pairs the map fill with the blind one."""
    out = tmp_path / "downtown"
    summary = run_recipe(REPO / "recipes" / "lopr_downtown.json", out, size="tiny", jobs=0, say=lambda m: None)
    assert all(s.get("output") is not None for s in summary["stages"].values())
    for store in ("store", "heldout_store"):
        manifest = json.loads((out / store / "nuscenes" / "synth_manifest.json").read_text())
        assert manifest["config"]["world"] == "downtown"
    for ev in ("eval_fills", "eval", "eval_heldout"):
        paired = {(p["a"], p["b"]) for p in json.loads((out / ev / "paired.json").read_text())}
        assert ("warp_fill_map", "warp_fill_blind") in paired
    assert ("all_fill_map", "plan_fill_blind") in {(p["a"], p["b"]) for p in
                                                   json.loads((out / "eval_heldout" / "paired.json").read_text())}


@pytest.mark.slow       # ~40 s: a tiny downtown store with cameras and two evaluations of five models
def test_the_downtown_confirmation_tiny_scores_the_given_models_on_its_own_downtown_store(tmp_path):
    """lopr_downtown_confirm.json at its tiny size with untrained tiny models given for lopr_downtown's:
    it builds its own downtown store and pairs the all-modality row with the trajectory-only one."""
    import torch
    from lopr_models import create_model, save_checkpoint

    torch.manual_seed(0)
    plan = save_checkpoint(create_model("lopr_tiny", ego_frame="planned"), tmp_path / "plan")
    given = {"lopr_downtown.lopr_ego_plan": plan, "lopr_downtown.lopr_ego_all": plan,
             "lopr_downtown.map_fill": save_checkpoint(create_model("map_fill_tiny"), tmp_path / "fill"),
             "lopr_downtown.map_fill_blind": save_checkpoint(create_model("map_fill_blind_tiny"), tmp_path / "blind")}
    out = tmp_path / "downtown_confirm"
    run_recipe(REPO / "recipes" / "lopr_downtown_confirm.json", out, size="tiny", stores=given, jobs=0,
               say=lambda m: None)
    manifest = json.loads((out / "confirm_store" / "nuscenes" / "synth_manifest.json").read_text())
    assert manifest["config"]["world"] == "downtown" and manifest["config"]["seed"] == 13
    paired = {(p["a"], p["b"]) for s in ("eval_15", "eval_30") for p in json.loads((out / s / "paired.json").read_text())}
    assert {("all_fill_map", "plan_fill_blind"), ("warp_fill_map", "warp_fill_blind")} <= paired


def test_from_a_run_finds_a_stage_that_names_another_recipes(tmp_path):
    """``--from outer=DIR`` for a stage that ``outer`` takes from ``inner`` (``recipe_stage``): the finished
    run keeps it in ``inner.STAGE``, not ``STAGE``; a stage the run has not finished still stops the run."""
    def write(name, stages):
        (tmp_path / f"{name}.json").write_text(json.dumps({"stages": stages}))
    write("inner", {"store": {"kind": "synthetic_store"}})
    write("outer", {"store": {"kind": "recipe_stage", "recipe": "inner", "stage": "store"}})
    write("confirm", {"store": {"kind": "recipe_stage", "recipe": "outer", "stage": "store"},
                      "eval": {"kind": "evaluate", "data": "@store"}})
    run = tmp_path / "outer_run"
    recipe = load_recipe(tmp_path / "confirm.json")
    with pytest.raises(RecipeError, match="stage 'store' is not done"):
        expand(recipe, {"outer": str(run)})
    (run / "inner.store").mkdir(parents=True)
    (run / "inner.store" / "stage.json").write_text(json.dumps({"output": "/data/store.zarr"}))
    stages = expand(recipe, {"outer": str(run)})
    assert stages["store"] == {"kind": "_done", "output": "/data/store.zarr"}
