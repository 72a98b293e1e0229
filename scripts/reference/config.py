"""Config loading. Configs live in weights-spec/configs/<name>.json and are shared with Rust."""
import copy
import json
import os

REPO_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
CONFIG_DIR = os.path.join(REPO_ROOT, "weights-spec", "configs")

# Configs published as model configs (fixture-only configs are listed separately).
MODEL_CONFIGS = ["stereoflow-l", "stereoflow-b", "stereoflow-s", "stereoflow-tiny"]
FIXTURE_CONFIGS = ["stereoflow-tiny", "stereoflow-tiny-vit", "stereoflow-tiny-lk"]


def list_configs():
    return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".json"))


def load_config(name_or_path, **overrides):
    """Load a config by name (or path). `overrides` replace top-level keys (e.g. iters=[2, 2])."""
    path = name_or_path
    if not os.path.exists(path):
        path = os.path.join(CONFIG_DIR, name_or_path + ".json")
    with open(path) as f:
        cfg = json.load(f)
    cfg = copy.deepcopy(cfg)
    for k, v in overrides.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k].update(v)
        else:
            cfg[k] = v
    return cfg


def config_json(cfg):
    """Canonical JSON text of a config (sorted keys, compact) as stored in safetensors metadata."""
    return json.dumps(cfg, sort_keys=True, separators=(",", ":"))
