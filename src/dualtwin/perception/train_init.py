"""A training run that starts from an exported detector: the ONNX model's weights back in YOLOv8n.

A training checkpoint (`run/weights/last.pt`) lives on the machine that trained; the ONNX model is what
the repo ships. So that a later run can go on from the shipped model where its checkpoint is gone,
`checkpoint_from_onnx` turns an ONNX export of YOLOv8n back into a checkpoint ultralytics trains from.

Ultralytics folds each convolution's BatchNorm into it before export: the ONNX holds W' = W·γ/√(σ² + ε)
and b' = β − μ·γ/√(σ² + ε), and γ, β, μ, σ² themselves are gone. Training needs a BatchNorm after each
convolution again, so each one is given statistics measured on training images: with z = W'∗x and m, v
the per-channel mean and variance of z over those images,

    running mean = m,  running variance = v,  γ = √(v + ε),  β = m + b'   ⇒   BN(z) = z + b'

in evaluation exactly (so the network computes what the ONNX computes: checked against onnxruntime
before the checkpoint is written), and in training, where BatchNorm divides by the batch's own
statistics, nearly (a batch's statistics are close to m and v).

Like training, this needs the `train` extra (torch, ultralytics, onnx).
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.perception.yolo import letterbox_image

CALIBRATION_IMAGES = 64  # training images whose convolution outputs give each BatchNorm its statistics
_CALIBRATION_BATCH = 16
_AGREEMENT_SCORE = 1e-3  # class scores (0..1) of the rebuilt network against onnxruntime's, at most
_AGREEMENT_BOX_PX = 0.05  # box centres and sizes (input pixels), at most
_FIXED_TENSORS = (".dfl.conv.weight",)  # the head's distribution-to-distance weights: fixed, never trained


@dataclass(frozen=True, kw_only=True)
class OnnxCheckpoint:
    """A checkpoint rebuilt from an ONNX export, and how closely it computes what the export computes."""

    path: Path  # the ultralytics checkpoint written
    onnx_path: Path
    classes: int
    tensors: int  # weights and biases taken from the ONNX
    max_score_difference: float  # against onnxruntime, on a calibration image
    max_box_difference_px: float


def _folded_weights(onnx_path: Path) -> tuple[dict[str, np.ndarray], int]:
    """Return each convolution's weight and bias by module name (`model.….weight`) and the class count."""
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load(str(onnx_path)).graph
    except Exception as error:  # onnx raises several types for a file that is not a model
        raise ConfigError(
            f"{onnx_path} is not an ONNX model ({error}): give an exported YOLOv8n .onnx"
        ) from None
    outputs = [[d.dim_value for d in out.type.tensor_type.shape.dim] for out in graph.output]
    if len(outputs) != 1 or len(outputs[0]) != 3 or outputs[0][1] < 5:
        raise ConfigError(
            f"{onnx_path} has outputs {outputs}, not a YOLOv8 detection head (1, 4 + classes, anchors)"
        )
    # By convolution, not by initializer name: an exporter may keep one copy of equal tensors (onnxslim
    # does, for the head's biases while they are still at their initial values) under one of the names.
    arrays = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    weights: dict[str, np.ndarray] = {}
    for node in graph.node:
        if node.op_type != "Conv" or len(node.input) < 2 or node.input[1] not in arrays:
            continue
        weight = node.input[1]
        if not weight.startswith("model.") or not weight.endswith(".weight") or weight in weights:
            raise ConfigError(
                f"{onnx_path}: convolution {node.name} has weight {weight!r}: this is not an ultralytics "
                "export of YOLOv8 (each convolution with a weight of its own, `model.….weight`)"
            )
        weights[weight] = arrays[weight]
        if len(node.input) > 2 and node.input[2] in arrays:
            weights[weight.removesuffix("weight") + "bias"] = arrays[node.input[2]]
    if not weights:
        raise ConfigError(
            f"{onnx_path} has no convolutions with weights: it is not an ultralytics export of YOLOv8"
        )
    return weights, outputs[0][1] - 4


def _calibration_batches(images: Sequence[Path], imgsz: int):
    """Yield float32 batches (n, 3, imgsz, imgsz) of letterboxed training images, RGB in 0..1."""
    for start in range(0, len(images), _CALIBRATION_BATCH):
        tensors = []
        for path in images[start : start + _CALIBRATION_BATCH]:
            rgb = np.asarray(Image.open(path).convert("RGB"))
            tensors.append(letterbox_image(rgb, imgsz)[0])
        yield np.concatenate(tensors)


def checkpoint_from_onnx(
    onnx_path: Path | str,
    model_yaml: Path,
    class_names: Sequence[str],
    calibration_images: Sequence[Path],
    out_path: Path,
    *,
    imgsz: int,
) -> OnnxCheckpoint:
    """Rebuild the YOLOv8n of `model_yaml` from an ONNX export and save it as an ultralytics checkpoint.

    class_names: the training data's classes (their count must be the model's). calibration_images:
    training images for the BatchNorm statistics (module doc). Raises ConfigError for a file that is not
    such an export, DeviceError where the rebuilt network does not compute what the ONNX computes.
    """
    import onnxruntime
    import torch
    from ultralytics import __version__ as ultralytics_version
    from ultralytics.nn.modules import Conv
    from ultralytics.nn.tasks import DetectionModel

    onnx_path = Path(onnx_path)
    if not onnx_path.is_file():
        raise ConfigError(f"{onnx_path} does not exist: give the .onnx file to start training from")
    weights, classes = _folded_weights(onnx_path)
    if classes != len(class_names):
        raise ConfigError(
            f"{onnx_path} detects {classes} classes and the training data has {len(class_names)} "
            f"({', '.join(class_names)}): start from a model of the same classes, or train from scratch"
        )
    if not calibration_images:
        raise ConfigError("no training images to measure the BatchNorm statistics on")
    model = DetectionModel(str(model_yaml), nc=classes, verbose=False)
    model.names = dict(enumerate(class_names))
    state = model.state_dict()
    bn_of = {
        f"{name}.conv.bias": module for name, module in model.named_modules() if isinstance(module, Conv)
    }
    folded_bias: dict[Conv, torch.Tensor] = {}
    with torch.no_grad():
        for name, array in weights.items():
            tensor = torch.from_numpy(array.copy())
            if name in bn_of:
                folded_bias[bn_of[name]] = tensor
            elif name in state and state[name].shape == tensor.shape:
                state[name].copy_(tensor)
            else:
                raise ConfigError(
                    f"{onnx_path}: weight {name} {tuple(tensor.shape)} has no place in {model_yaml.name} "
                    f"with {classes} classes: the file is another model than YOLOv8n at this scale"
                )
        given = set(weights)
        missing = [
            key
            for key, _ in model.named_parameters()
            if ".bn." not in key and key not in given and not key.endswith(_FIXED_TENSORS)
        ]
        convs = [m for m in model.modules() if isinstance(m, Conv) and isinstance(m.bn, torch.nn.BatchNorm2d)]
        missing += [f"bias of the convolution before {m.bn}" for m in convs if m not in folded_bias]
        if missing:
            raise ConfigError(f"{onnx_path} lacks weights the model has: {', '.join(missing[:5])}")
        sums = _bn_statistics(model, convs, folded_bias, calibration_images, imgsz)
        for conv in convs:
            mean, variance = sums[conv]
            bn = conv.bn
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(variance)
            bn.weight.copy_(torch.sqrt(variance + bn.eps))
            bn.bias.copy_(mean + folded_bias[conv])
    score_difference, box_difference = _agreement(model, onnxruntime, onnx_path, calibration_images[0], imgsz)
    if score_difference > _AGREEMENT_SCORE or box_difference > _AGREEMENT_BOX_PX:
        raise DeviceError(
            f"the network rebuilt from {onnx_path} does not compute what the file computes (class scores "
            f"differ by up to {score_difference:.2g}, boxes by {box_difference:.2g} px): train from scratch"
        )
    out_path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = {
        "epoch": -1,  # not a run to resume: a start
        "best_fitness": None,
        "model": model.float(),
        "ema": None,
        "updates": None,
        "optimizer": None,
        "train_args": {},
        "date": datetime.datetime.now(datetime.UTC).isoformat(),
        "version": ultralytics_version,
    }
    torch.save(checkpoint, out_path)
    return OnnxCheckpoint(
        path=out_path,
        onnx_path=onnx_path,
        classes=classes,
        tensors=len(weights),
        max_score_difference=score_difference,
        max_box_difference_px=box_difference,
    )


def _bn_statistics(model, convs, folded_bias, images: Sequence[Path], imgsz: int) -> dict:
    """Per convolution: the mean and variance of each output channel on the images (BatchNorm = + b')."""
    import torch

    sums: dict = {}

    def record(conv):
        def hook(module, inputs, output) -> None:
            values = output.double().transpose(0, 1).reshape(output.shape[1], -1)
            count, total, squares = sums.get(conv, (0, 0.0, 0.0))
            sums[conv] = (count + values.shape[1], total + values.sum(1), squares + (values**2).sum(1))

        return hook

    for conv in convs:  # while measuring, each BatchNorm adds the folded bias and nothing else
        bn = conv.bn
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0)
        bn.weight.fill_(float(np.sqrt(1.0 + bn.eps)))
        bn.bias.copy_(folded_bias[conv])
    handles = [conv.conv.register_forward_hook(record(conv)) for conv in convs]
    model.eval()
    try:
        for batch in _calibration_batches(images, imgsz):
            model(torch.from_numpy(batch))
    finally:
        for handle in handles:
            handle.remove()
    moments = {}
    for conv, (count, total, squares) in sums.items():
        mean = total / count
        moments[conv] = (mean.float(), (squares / count - mean**2).clamp(min=0.0).float())
    return moments


def _agreement(model, onnxruntime, onnx_path: Path, image: Path, imgsz: int) -> tuple[float, float]:
    """Return the largest class-score and box differences of the model against the ONNX on one image."""
    import torch

    batch = next(_calibration_batches([image], imgsz))
    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    expected = session.run(None, {session.get_inputs()[0].name: batch})[0]
    model.eval()
    with torch.no_grad():
        output = model(torch.from_numpy(batch))
    got = (output[0] if isinstance(output, (tuple, list)) else output).numpy()
    if got.shape != expected.shape:
        raise DeviceError(
            f"the network rebuilt from {onnx_path} outputs {got.shape}, the file {expected.shape}"
        )
    difference = np.abs(got.astype(np.float64) - expected)
    return float(difference[:, 4:].max()), float(difference[:, :4].max())
