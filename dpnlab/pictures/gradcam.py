"""Grad-CAM heat maps of the chosen actions (the paper's Fig. 12), on the net's last conv layer's
rectified feature maps (:func:`cam_layer`).

The maths half of ``dpnlab gradcam`` (the command lives in :mod:`dpnlab.commands.rollout`): importing the
``grad-cam`` package without torchvision, the target that explains an action, the maps and their
overlay on the observation.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from dpnlab.errors import InputError

TARGETS = ("action", "margin")   # gradcam: what the heat map explains (see :func:`gradcam_maps`)
# margin by default: the raw output of Q/P carries a level shared by all actions, which cannot change
# the greedy choice and which Grad-CAM (positive evidence only) turns into blank maps (seen on DQN/DDPN)
DEFAULT_TARGET = "margin"


def to_rgb(image: np.ndarray) -> np.ndarray:
    """A grey (H, W[, 1]) or colour observation as contiguous uint8 RGB."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    return np.ascontiguousarray(image[..., :3], dtype=np.uint8)


def import_gradcam():
    """``pytorch_grad_cam``'s ``GradCAM``, ``ClassifierOutputTarget`` and ``show_cam_on_image``.

    grad-cam is installed with ``pip install --no-deps grad-cam`` (see the Makefile): its
    declared dependencies include torchvision, and pip would replace our pinned CPU torch with
    the one PyPI's torchvision wants (PyPI's torchvision does not run on the local CPU build:
    "operator torchvision::nms does not exist"). The package's ``__init__`` and
    ``utils/model_targets.py`` / ``utils/image.py`` import torchvision at module level, but the
    Grad-CAM path used here (``BaseCAM``, ``ClassifierOutputTarget``, ``scale_cam_image``,
    ``show_cam_on_image``) never calls it: torchvision only serves ``preprocess_image``, the
    detection targets (``box_iou``) and SESS (``resize``). So when torchvision cannot be
    imported, a stub stands in for it while ``pytorch_grad_cam`` is imported, and is taken
    out of ``sys.modules`` again right after, so nothing else ever sees a fake torchvision.
    Calling any of the stub's functions raises.
    """
    import importlib
    import types
    try:
        import torchvision  # noqa: F401  (a working one: nothing to do)
        stubbed: list[str] = []
    except Exception:        # missing, or PyPI's build against another torch (RuntimeError)
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]

        def unavailable(*_a: Any, **_k: Any) -> Any:
            raise RuntimeError("torchvision is not installed: this part of pytorch_grad_cam is not available")

        stub = {name: types.ModuleType(name) for name in
                ("torchvision", "torchvision.transforms", "torchvision.transforms.functional", "torchvision.ops")}
        stub["torchvision"].transforms = stub["torchvision.transforms"]
        stub["torchvision"].ops = stub["torchvision.ops"]
        stub["torchvision.transforms"].functional = stub["torchvision.transforms.functional"]
        for attr in ("Compose", "Normalize", "ToTensor", "Resize"):
            setattr(stub["torchvision.transforms"], attr, unavailable)
        stub["torchvision.transforms.functional"].resize = unavailable
        stub["torchvision.ops"].box_iou = unavailable
        sys.modules.update(stub)
        stubbed = list(stub)
    try:
        cam_module = importlib.import_module("pytorch_grad_cam")
        targets = importlib.import_module("pytorch_grad_cam.utils.model_targets")
        image = importlib.import_module("pytorch_grad_cam.utils.image")
    except ImportError as err:
        raise InputError(f"gradcam: the grad-cam package is missing or incomplete ({err}); "
                         "install it with `make install` (pip install --no-deps grad-cam ttach "
                         "opencv-python-headless)") from None
    finally:
        for name in stubbed:
            sys.modules.pop(name, None)
    return cam_module.GradCAM, targets.ClassifierOutputTarget, image.show_cam_on_image


def last_conv(net):
    """The net's last ``Conv2d`` (the Nature torso's 64×3×3/1)."""
    import torch
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    if not convs:
        raise InputError("gradcam: the net has no convolution layer")
    return convs[-1]


def cam_layer(net):
    """The Grad-CAM target layer: the rectified feature maps of the last conv layer, i.e. the
    ``ReLU`` module that follows the last ``Conv2d`` (Selvaraju et al.: the maps A^k are the
    last conv layer's activations, after its non-linearity; the Nature torso is
    ``Conv2d, ReLU, ..., Conv2d, ReLU, Flatten``). Hooking the ``Conv2d`` itself would weigh
    the pre-activations, negative parts included, with gradients that ignore the ReLU's gate.
    A net whose last conv is not followed by a ``ReLU`` module (a functional activation) falls
    back to the conv."""
    import torch
    conv = last_conv(net)
    modules = list(net.modules())
    after = modules[modules.index(conv) + 1:]
    if after and isinstance(after[0], torch.nn.ReLU):
        if after[0].inplace:   # an in-place ReLU overwrites the conv output the hooks hold
            raise InputError("gradcam: the ReLU after the last conv layer is in-place; Grad-CAM needs its output")
        return after[0]
    return conv


class ActionMargin:
    """Grad-CAM target ``P(s,a) − mean_b P(s,b)``: how far action ``a`` stands above the others.

    Why it exists: the net's raw output for an action is mostly a shared level (V(s); with
    reacher's negative rewards a value far below 0) that the features push *down*. Grad-CAM keeps
    only positive evidence (a ReLU over the weighted feature maps), so the map of the raw output
    is often zero everywhere (measured on smoke checkpoints: DQN and Dueling DPN blank on all
    steps, DPN not). The margin drops the shared level, which cannot change the greedy choice,
    and explains what makes ``a`` the argmax.
    """

    def __init__(self, action: int):
        self.action = int(action)

    def __call__(self, output):
        return output[..., self.action] - output.mean(-1)


def gradcam_maps(net, observations: Sequence[np.ndarray], actions: Sequence[int],
                 target: str = DEFAULT_TARGET) -> np.ndarray:
    """Grad-CAM of ``actions[k]`` on ``observations[k]`` (uint8 HxWxC), one backward pass for
    all: (K, H, W) float32 in [0, 1], at the observation's size, on :func:`cam_layer`'s maps.
    ``target="action"``: the action's output (``ClassifierOutputTarget(a)``); ``"margin"``: :class:`ActionMargin`.

    pytorch_grad_cam reads the input as NCHW (it sizes the maps from the last two dims), while
    our nets take uint8 NHWC and scale it themselves (:class:`dpnlab.nets.NatureTorso`). A thin
    wrapper takes NCHW floats in [0, 255] and hands the net NHWC, so the net's own scaling is
    the one used and the maps are of exactly the function that chose the action.
    """
    import torch
    GradCAM, Target, _ = import_gradcam()

    class NHWC(torch.nn.Module):
        def __init__(self, inner: torch.nn.Module):
            super().__init__()
            self.inner = inner

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.inner(x.permute(0, 2, 3, 1).contiguous())

    device = next(net.parameters()).device
    x = torch.from_numpy(np.stack([np.asarray(o) for o in observations])).permute(0, 3, 1, 2).float().to(device)
    with GradCAM(model=NHWC(net), target_layers=[cam_layer(net)]) as cam:
        make = Target if target == "action" else ActionMargin
        maps = cam(input_tensor=x, targets=[make(int(a)) for a in actions])
    return np.asarray(maps, dtype=np.float32)


def overlay(observation: np.ndarray, cam_map: np.ndarray) -> np.ndarray:
    """The heat map (jet) over the observation, half and half, uint8 RGB at the observation's size."""
    _, _, show = import_gradcam()
    return show(to_rgb(observation).astype(np.float32) / 255.0, cam_map, use_rgb=True, image_weight=0.5)


