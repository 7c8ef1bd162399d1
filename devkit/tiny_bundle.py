"""A tiny hand-built bundle (onnx helper API, random linear weights) for server tests that need no training.

``make_tiny_bundle(models_dir, name, version)`` writes ``<models_dir>/<name>/<version>/`` through
server.bundle.write_bundle and returns its path; ``reference_eps`` / ``reference_cond`` are the same
graphs in numpy, so a test can check the ORT policy against an independent computation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from server.bundle import BundleMeta, ObsSpec, write_bundle

OBS_SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "image": {"shape": [8, 8, 3], "dtype": "uint8", "image": True},
}
HORIZON, ACTION_DIM, N_OBS, N_ACT, COND = 8, 2, 2, 4, 6


def weights(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    w = {}
    for k, s in OBS_SPEC.items():
        w[f"W_{k}"] = (rng.standard_normal((N_OBS * int(np.prod(s["shape"])), COND)) * 0.1).astype(np.float32)
    w["Wa"] = (np.eye(ACTION_DIM) * 0.95 + rng.standard_normal((ACTION_DIM, ACTION_DIM)) * 0.05).astype(np.float32)
    w["Wc"] = (rng.standard_normal((COND, ACTION_DIM)) * 0.5).astype(np.float32)
    return w


def reference_cond(obs: dict, w: dict) -> np.ndarray:
    cond = 0
    for k, s in OBS_SPEC.items():
        x = obs[k].astype(np.float32)
        if s["image"]:
            x = x * np.float32(1 / 255)
        cond = cond + x.reshape(x.shape[0], -1) @ w[f"W_{k}"]
    return cond.astype(np.float32)


def reference_eps(x: np.ndarray, t: np.ndarray, cond: np.ndarray, w: dict) -> np.ndarray:
    tt = (t.astype(np.float32) * np.float32(0.01)).reshape(-1, 1, 1)
    return (x @ w["Wa"] + np.tanh((cond @ w["Wc"])[:, None, :] + tt) * np.float32(0.3)).astype(np.float32)


def _encoder(w: dict) -> onnx.ModelProto:
    nodes, inits, inputs = [], [], []
    terms = []
    inits.append(numpy_helper.from_array(np.array([0, -1], dtype=np.int64), "flat_shape"))
    inits.append(numpy_helper.from_array(np.array(1 / 255, dtype=np.float32), "inv255"))
    for k, s in OBS_SPEC.items():
        et = TensorProto.UINT8 if s["dtype"] == "uint8" else TensorProto.FLOAT
        inputs.append(helper.make_tensor_value_info(k, et, ["B", N_OBS, *s["shape"]]))
        nodes.append(helper.make_node("Cast", [k], [f"{k}_f"], to=TensorProto.FLOAT))
        src = f"{k}_f"
        if s["image"]:
            nodes.append(helper.make_node("Mul", [src, "inv255"], [f"{k}_s"]))
            src = f"{k}_s"
        nodes.append(helper.make_node("Reshape", [src, "flat_shape"], [f"{k}_flat"]))
        inits.append(numpy_helper.from_array(w[f"W_{k}"], f"W_{k}"))
        nodes.append(helper.make_node("MatMul", [f"{k}_flat", f"W_{k}"], [f"{k}_c"]))
        terms.append(f"{k}_c")
    nodes.append(helper.make_node("Sum", terms, ["global_cond"]))
    out = helper.make_tensor_value_info("global_cond", TensorProto.FLOAT, ["B", COND])
    g = helper.make_graph(nodes, "obs_encoder", inputs, [out], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def _noise_pred(w: dict) -> onnx.ModelProto:
    inits = [
        numpy_helper.from_array(w["Wa"], "Wa"),
        numpy_helper.from_array(w["Wc"], "Wc"),
        numpy_helper.from_array(np.array(0.01, dtype=np.float32), "tscale"),
        numpy_helper.from_array(np.array([-1, 1, 1], dtype=np.int64), "t_shape"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
        numpy_helper.from_array(np.array(0.3, dtype=np.float32), "gain"),
    ]
    nodes = [
        helper.make_node("MatMul", ["sample", "Wa"], ["xa"]),
        helper.make_node("MatMul", ["global_cond", "Wc"], ["ca"]),
        helper.make_node("Unsqueeze", ["ca", "axis1"], ["ca3"]),
        helper.make_node("Cast", ["timestep"], ["tf"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["tf", "tscale"], ["ts"]),
        helper.make_node("Reshape", ["ts", "t_shape"], ["t3"]),
        helper.make_node("Add", ["ca3", "t3"], ["s1"]),
        helper.make_node("Tanh", ["s1"], ["th"]),
        helper.make_node("Mul", ["th", "gain"], ["g"]),
        helper.make_node("Add", ["xa", "g"], ["eps"]),
    ]
    inputs = [
        helper.make_tensor_value_info("sample", TensorProto.FLOAT, ["B", HORIZON, ACTION_DIM]),
        helper.make_tensor_value_info("timestep", TensorProto.INT64, ["B"]),
        helper.make_tensor_value_info("global_cond", TensorProto.FLOAT, ["B", COND]),
    ]
    out = helper.make_tensor_value_info("eps", TensorProto.FLOAT, ["B", HORIZON, ACTION_DIM])
    g = helper.make_graph(nodes, "noise_pred", inputs, [out], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def tiny_meta(name: str = "tiny", version: str = "1") -> BundleMeta:
    return BundleMeta(
        name=name,
        version=version,
        algo="dpag",
        obs_spec={k: ObsSpec.from_json(s) for k, s in OBS_SPEC.items()},
        action_dim=ACTION_DIM,
        horizon=HORIZON,
        n_obs_steps=N_OBS,
        n_action_steps=N_ACT,
        num_train_timesteps=100,
        default_steps=10,
        max_steps=100,
        normalizer={
            "action": {"scale": [2.0, 0.5], "offset": [0.1, -0.2]},
            "obs": {"agent_pos": {"scale": [1.0, 1.0], "offset": [0.0, 0.0]}},  # identity: the graph takes raw values
        },
        training={"task": "tiny", "episodes": 0, "epochs": 0, "final_losses": {}},
    )


def make_tiny_bundle(models_dir, name: str = "tiny", version: str = "1", seed: int = 0) -> Path:
    w = weights(seed)
    files = {
        "obs_encoder.onnx": _encoder(w).SerializeToString(),
        "noise_pred.onnx": _noise_pred(w).SerializeToString(),
    }
    return write_bundle(Path(models_dir) / name / version, tiny_meta(name, version), files)


def random_obs(batch: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """One request's obs (n_obs_steps, *shape) per key, or a batch of them when ``batch`` is given."""
    rng = np.random.default_rng(seed)
    lead = (N_OBS,) if batch is None else (batch, N_OBS)
    return {
        "agent_pos": rng.standard_normal((*lead, 2)).astype(np.float32),
        "image": rng.integers(0, 256, (*lead, 8, 8, 3), dtype=np.uint8),
    }
