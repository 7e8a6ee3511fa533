"""The PyTorch model back from an exported ONNX file, and a trained model from a policy folder.

Run folders (runs/) are scratch: a shipped policy folder is what survives. `load_trained` accepts one
wherever it takes a run folder, so that a new A3 can be built on the shipped M1 (`follower export --m1
policies/a1`) and a run can start from a shipped model (`follower train --init policies/a2`).

The export folded some BatchNorms into the convolution before them (ONNX's constant folding); those
come back as identities (weight 1, bias 0, mean 0, variance 1 - eps), so the model computes what the
ONNX graph computes. `unfold_batchnorms` makes them identities that also hold in training mode, where
BatchNorm normalises by the batch's statistics instead of the running ones.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from follower.learn import models

VIEW_SCOPE = "/view/"  # the nodes of M1's view head (follower.learn.view)


def module_from_onnx(path: str | Path, kind: str, pose_head: str = "cartesian") -> torch.nn.Module:
    """follower.learn.models' `kind` (M1 with `pose_head`) holding the weights of exported file `path` (eval mode).

    The exported nodes keep the modules' names (`/backbone/stem/Conv`), which is how each weight finds
    its module. `model.folded_batchnorms` lists the BatchNorms that came back as identities."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in graph.initializer}
    model = models.build(kind, pose_head).eval()
    modules = dict(model.named_modules())
    loaded = set()
    for node in graph.node:
        if node.op_type not in ("Conv", "Gemm", "BatchNormalization") or node.name.startswith(VIEW_SCOPE):
            continue  # a view head (follower.learn.view) is no part of the trained M1
        name = node.name.strip("/").rsplit("/", 1)[0].replace("/", ".").replace("head.head.", "head.")
        module = modules.get(name)
        if module is None:
            raise ValueError(f"{path}: node {node.name!r} matches no module of {kind}")
        if node.op_type == "BatchNormalization":
            for attr, i in (("weight", 1), ("bias", 2), ("running_mean", 3), ("running_var", 4)):
                getattr(module, attr).data.copy_(weights[node.input[i]])
        else:
            module.weight.data.copy_(weights[node.input[1]].reshape(module.weight.shape))
            module.bias.data.copy_(weights[node.input[2]])
        loaded.add(name)
    missing = [n for n, m in modules.items() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)) and n not in loaded]
    if missing:
        raise ValueError(f"{path}: no weights for {missing} of {kind}")
    folded = []
    for name, module in modules.items():
        if isinstance(module, torch.nn.BatchNorm2d) and name not in loaded:
            module.weight.data.fill_(1.0)
            module.bias.data.zero_()
            module.running_mean.zero_()
            module.running_var.fill_(1.0 - module.eps)
            folded.append(name)
    model.folded_batchnorms = folded
    return model


@torch.no_grad()
def unfold_batchnorms(model: torch.nn.Module, *inputs: torch.Tensor) -> None:
    """Give each folded BatchNorm the statistics its input has in training mode on `inputs` (a batch of
    real data) and the scale and shift that undo them: still the identity in eval mode, and the identity
    in training mode on that batch (about it on batches like it), so a warm start does not begin by
    rescaling those channels. The other BatchNorms' running statistics are left as they were."""
    folded = {n: m for n, m in model.named_modules() if n in getattr(model, "folded_batchnorms", ())}
    saved = {k: v.clone() for k, v in model.state_dict().items() if "running_" in k or "num_batches" in k}

    def fit(module, args):  # before the module runs, so the BatchNorms after it see its real output
        x = args[0].float()
        mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3), unbiased=False)
        module.weight.data.copy_(torch.sqrt(var + module.eps))
        module.bias.data.copy_(mean)
        module.running_mean.copy_(mean)
        module.running_var.copy_(var)

    handles = [m.register_forward_pre_hook(fit) for m in folded.values()]
    was_training = model.training
    model.train()
    try:
        model(*inputs)
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    fitted = {k: v for k, v in model.state_dict().items() if k.rsplit(".", 1)[0] in folded}
    model.load_state_dict({**model.state_dict(), **saved, **fitted})
    model.folded_batchnorms = []


def is_policy_folder(path: str | Path) -> bool:
    return (Path(path) / "policy.toml").is_file()


def load_from_policy(folder: str | Path, role: str | None = None) -> tuple[torch.nn.Module, dict]:
    """The model of `role` in policy `folder` and a record shaped like a run's model.pt (kind, config,
    provenance, plus `source` = the ONNX file and `sha256`). `role` may be left out when the folder has
    one learnt model."""
    from follower.policy.manifest import load_manifest

    folder = Path(folder)
    manifest = load_manifest(folder)  # checks the files and their sha256
    roles = list(manifest.models)
    if role is None:
        if len(roles) != 1:
            raise ValueError(f"{folder} holds {roles}: say which one")
        role = roles[0]
    if role not in manifest.models:
        raise ValueError(f"{folder} ({manifest.approach}) holds no {role} (it has {roles})")
    entry = manifest.models[role]
    if manifest.quantization is not None and role in manifest.quantization.source_sha256:
        raise ValueError(f"{folder}: its {role} is int8 ({manifest.quantization.format}); use the fp32 policy "
                         f"it was made from ({manifest.quantization.source})")
    training = manifest.provenance.training.get(role) if manifest.provenance is not None else None
    provenance = training.model_dump() if training is not None else {}
    provenance.setdefault("dataset", manifest.provenance.dataset if manifest.provenance else None)
    provenance.setdefault("dataset_sha256", manifest.provenance.dataset_sha256 if manifest.provenance else None)
    pose_head = (training.pose_head if training is not None else None) or "cartesian"
    model = module_from_onnx(folder / entry.file, role, pose_head)
    record = {"kind": role, "config": {"pose_head": pose_head}, "provenance": provenance,
              "source": str(folder / entry.file), "sha256": entry.sha256}
    if role == "m1" and manifest.view is not None:  # the file holds a view head: what describes it goes along
        record["view"] = manifest.view.model_dump(mode="json", exclude_none=True)
    if role == "m1" and manifest.range_guard is not None:  # so do the distances it was trained on
        record["range_guard"] = manifest.range_guard.model_dump(mode="json")
    return model, record


def onnx_pose_predictions(onnx_path: str | Path, image: np.ndarray, batch: int = 256,
                          mirror_average: bool = False) -> np.ndarray:
    """M1's pose estimates (N, 4) float32 for uint8 images (N, 60, 108, 3), through ONNX Runtime as flown
    (with `mirror_average`, averaged with its estimates on the mirrored frames, as such a policy flies)."""
    from follower.core.mirror import mirror_averaged
    from follower.policy.onnx import session

    sess = session(str(onnx_path), threads=torch.get_num_threads())
    out = np.empty((len(image), 4), dtype=np.float32)

    def m1(frames):
        return {"pose": sess.run(["pose"], {"image": np.ascontiguousarray(frames)})[0]}

    for i in range(0, len(image), batch):
        chunk = image[i:i + batch]
        out[i:i + batch] = (mirror_averaged(m1, chunk) if mirror_average else m1(chunk))["pose"]
    return out
