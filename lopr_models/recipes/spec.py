"""Recipe files: reading, size overrides, ``@stage`` references, and the stages of other recipes."""
from __future__ import annotations

import copy
import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

__all__ = ["STAGE_KINDS", "DONE", "RecipeError", "load_recipe", "refs", "string_refs", "resolve", "expand", "closure"]

STAGE_KINDS = ("synthetic_store", "recipe_stage", "train_vaegan", "train_lopr", "train_baseline", "train_diffusion",
               "encode", "reconstruction", "evaluate", "benchmark")
DONE = "stage.json"

#: ``@stage`` or ``@stage/sub/path`` at the start of a string or after ``=`` (inside a model spec's
#: options: ``"@lopr::diffusion=@diffusion&steps=5"`` names the stages ``lopr`` and ``diffusion``).
_REF = re.compile(r"(?:^|(?<==))@([A-Za-z0-9_.\-]+)((?:/[^&,]*)?)")


class RecipeError(ValueError):
    """A recipe file that cannot be run as written (the message names the file and the field)."""


def _merge(base: Any, over: Any) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base.get(k), v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


def load_recipe(path: str | os.PathLike, size: str = "full") -> dict:
    """The recipe at ``path`` with the overrides of ``size`` merged in (``full``: none), checked."""
    from ..jsonfile import read_json

    p = Path(path)
    try:
        data = read_json(p, "recipe", RecipeError)
    except FileNotFoundError as e:
        raise RecipeError(str(e)) from None
    if not isinstance(data, dict) or not isinstance(data.get("stages"), dict) or not data["stages"]:
        raise RecipeError(f"{p}: a recipe is a JSON object with a non-empty 'stages' object")
    sizes = data.pop("sizes", {}) or {}
    if size != "full":
        if size not in sizes:
            raise RecipeError(f"{p}: no size {size!r} (sizes: full{''.join(', ' + s for s in sizes)})")
        data = _merge(data, sizes[size])
    data["stages"] = {k: v for k, v in data["stages"].items() if v is not None}   # a size may drop stages
    data.setdefault("name", p.stem)
    data["_path"], data["_size"] = str(p.resolve()), size
    for name, st in data["stages"].items():
        if not isinstance(st, dict) or st.get("kind") not in STAGE_KINDS:
            raise RecipeError(f"{p}: stage {name!r} needs a 'kind', one of {', '.join(STAGE_KINDS)}")
        for ref in refs(st):
            if ref not in data["stages"]:
                raise RecipeError(f"{p}: stage {name!r} names '@{ref}', which is not a stage")
    return data


def string_refs(s: str) -> list[str]:
    """The stages a string names, in order (``"@lopr::diffusion=@dec"`` -> ``["lopr", "dec"]``)."""
    return [m.group(1) for m in _REF.finditer(s)]


def refs(obj: Any) -> set[str]:
    if isinstance(obj, str):
        return set(string_refs(obj))
    if isinstance(obj, dict):
        return set().union(*(refs(v) for v in obj.values())) if obj else set()
    if isinstance(obj, list):
        return set().union(*(refs(v) for v in obj)) if obj else set()
    return set()


def resolve(obj: Any, outputs: Mapping[str, Any]) -> Any:
    if isinstance(obj, str):
        whole = _REF.fullmatch(obj)
        if whole and not whole.group(2):
            return outputs[whole.group(1)]          # a whole-string reference keeps its output's type
        return _REF.sub(lambda m: f"{outputs[m.group(1)]}{m.group(2)}", obj)
    if isinstance(obj, dict):
        return {k: resolve(v, outputs) for k, v in obj.items()}
    if isinstance(obj, list):
        return [resolve(v, outputs) for v in obj]
    return obj


def expand(recipe: dict, reuse: Mapping[str, str]) -> dict[str, dict]:
    """Stages with ``recipe_stage`` entries replaced by the other recipe's stages (prefixed), or by
    the output of a finished run of it (``reuse``).

    A stage is named after the recipe that defines it, not the path that reached it: ``table2.store``
    reached directly and through ``lopr_ego_frame`` is one stage, built once."""
    stages: dict[str, dict] = {}
    folder = Path(recipe["_path"]).parent
    for name, st in recipe["stages"].items():
        if st["kind"] != "recipe_stage":
            stages[name] = st
            continue
        other = load_recipe(folder / f"{st['recipe']}.json", recipe["_size"])
        if st["recipe"] in reuse:
            done = Path(reuse[st["recipe"]]) / _stage_folder(other, st["stage"]) / DONE
            if not done.is_file():
                raise RecipeError(f"--from {st['recipe']}={reuse[st['recipe']]}: its stage {st['stage']!r} is not done")
            stages[name] = {"kind": "_done", "output": json.loads(done.read_text())["output"]}
            continue
        sub = expand(other, reuse)
        needed = closure(sub, st["stage"])
        prefix = f"{st['recipe']}."
        for n in needed:
            # a stage of a deeper recipe already has its defining recipe's name (``table2.store``)
            stages.setdefault(_canonical(n, prefix), _rename_refs(sub[n], prefix))
        stages[name] = {"kind": "_alias", "of": prefix + st["stage"]}
    return stages


def follow_recipe_stage(recipe: dict, stage: str) -> tuple[str | None, str, dict]:
    """Where ``stage`` of ``recipe`` is defined, following ``recipe_stage`` entries into the recipes
    they name: ``(the defining recipe's name, None for recipe itself; the stage's name there; its
    definition)``. ``lopr_motion``'s ``lopr_ego_cv`` is ``("lopr_ego_frame", "lopr_ego_cv", {...})``."""
    owner, st = None, recipe["stages"].get(stage)
    while st is not None and st["kind"] == "recipe_stage":
        owner, stage = st["recipe"], st["stage"]
        st = load_recipe(Path(recipe["_path"]).parent / f"{owner}.json", recipe.get("_size", "full"))["stages"].get(stage)
    if st is None:
        raise RecipeError(f"recipe {owner or recipe.get('name', '?')!r} has no stage {stage!r}")
    return owner, stage, st


def _stage_folder(recipe: dict, stage: str) -> str:
    """The folder of ``stage`` in a finished run of ``recipe``: its own, or for a stage that names
    another recipe's (``recipe_stage``) the folder of the stage it stands for (``lopr_motion``'s
    ``lopr_ego_cv`` lives in ``lopr_ego_frame.lopr_ego_cv``)."""
    owner, name, _ = follow_recipe_stage(recipe, stage)
    return name if owner is None else f"{owner}.{name}"


def _canonical(name: str, prefix: str) -> str:
    """A sub-recipe's stage name at this level: its own stages take its prefix; stages it took from a
    deeper recipe keep that recipe's (recipe stage names hold no dots)."""
    return name if "." in name else prefix + name


def _rename_refs(obj: Any, prefix: str) -> Any:
    if isinstance(obj, str):               # (a sub-path stays behind the renamed stage)
        return _REF.sub(lambda m: f"@{_canonical(m.group(1), prefix)}{m.group(2)}", obj)
    if isinstance(obj, dict):
        return {k: _rename_refs(v, prefix) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rename_refs(v, prefix) for v in obj]
    return obj


def closure(stages: dict[str, dict], target: str) -> list[str]:
    seen: list[str] = []

    def visit(n: str) -> None:
        if n in seen:
            return
        st = stages[n]
        for r in sorted(refs(st) | ({st["of"]} if st.get("kind") == "_alias" else set())):
            visit(r)
        seen.append(n)

    visit(target)
    return seen


