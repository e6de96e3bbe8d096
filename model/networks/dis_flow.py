"""The ``dis`` initial flow generator: OpenCV's DIS optical flow (Kroeger et al. 2016) behind the IFG interface.

It has no weights and runs fast on a CPU, so the ``cpu`` preset can use it in place of PWC-Net. It is not
differentiable: its output carries no gradient and it never learns (F2FPE's Final Flow Generator refines
it). Its FLOPs are not counted by torch's FLOP counter, and our benchmark reports it as 0 GFLOP.

Flow convention as :class:`model.networks.pwc_net.PWCNet`: ``F_{0->1}`` in input pixels.

``upsample``: DIS matches fixed-size patches (8 px for ``fast``, 12 px for ``medium``), which at the ``cpu``
preset's 96x320 input cover a large part of the road and smear the fast motion near the car. Computing the flow
on images upsampled ``k`` times (bilinear), then area-averaging it back and dividing by ``k``, shrinks each
patch's footprint ``k`` times. Measured on a rendered kitti-like drive (seed 1, 800 frames) by solving PnP
from the flow and the renderer's exact depth at 96x320: t_err 15.2 % (``fast``), 5.4 % (``medium``),
2.3 % (``medium``, ``upsample=2``), and 1.3 % from ``medium`` on the 188x620 render itself. Cost per pair on
one core: 0.5, 5 and 12 ms.

``passes``: DIS reads long flows short (the fast road near the car), and at 96x320 that bias tilts every pose
solved from it: PnP from ``medium`` x2 flow and exact depth pitches 0.009 deg/frame too far on the same drive
(0.0006 with the renderer's true flow). Each further pass warps the second image by the flow so far (bilinear,
border pixels repeated) and adds DIS's flow from the first image to the warped one, the residual motion, which is
short and read well. With ``passes=2`` the pitch bias falls to 0.002 deg/frame and the PnP bound to 1.5 % /
0.97 deg/100 m (2.3 / 1.40 with one pass; ``scripts/flow_pnp_bound.py --passes 2``). End to end the learned
estimator then runs 0.86x as many pairs per second (28.7 against 33.3 on kitti-like seed 1, same bench run).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

PRESETS = ("ultrafast", "fast", "medium")


class DISFlow(nn.Module):
    """Two RGB images ``(B,3,H,W)`` in [0,1] -> flow ``F_{0->1}`` ``(B,2,H,W)`` pixels (no gradient).

    Args:
        preset: OpenCV DIS preset, ``ultrafast``, ``fast`` or ``medium``.
        upsample: compute the flow at this many times the input size (see the module doc); 1 for none.
        passes: DIS runs, the later ones on the residual motion after warping (see the module doc); 1 for one.
    """

    def __init__(self, preset: str = "fast", upsample: int = 1, passes: int = 1) -> None:
        super().__init__()
        if preset not in PRESETS:
            raise ValueError(f"DIS preset must be one of {PRESETS}, got {preset!r}")
        if not isinstance(upsample, int) or upsample < 1:
            raise ValueError(f"DIS upsample must be an integer >= 1, got {upsample!r}")
        if not isinstance(passes, int) or passes < 1:
            raise ValueError(f"DIS passes must be an integer >= 1, got {passes!r}")
        self.preset = preset
        self.upsample = upsample
        self.passes = passes
        self._dis = None  # created on first use: the OpenCV object cannot be pickled or deep-copied

    def _flow_engine(self):
        if self._dis is None:
            import cv2

            code = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[self.preset]
            self._dis = cv2.DISOpticalFlow_create(code)
        return self._dis

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_dis"] = None
        return state

    @staticmethod
    def to_gray_u8(images: torch.Tensor) -> np.ndarray:
        """RGB ``(B,3,H,W)`` float in [0,1] -> gray ``(B,H,W)`` uint8 (ITU-R 601 luma)."""
        weights = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float32, device=images.device)
        gray = torch.einsum("bchw,c->bhw", images.detach().float(), weights)
        return (gray.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()

    def _flow(self, gray0: np.ndarray, gray1: np.ndarray) -> np.ndarray:
        """Gray ``(H,W)`` uint8 pair -> flow ``(H,W,2)`` float32 pixels at that size."""
        import cv2

        h, w = gray0.shape
        if self.upsample > 1:
            big = (w * self.upsample, h * self.upsample)
            gray0 = cv2.resize(gray0, big, interpolation=cv2.INTER_LINEAR)
            gray1 = cv2.resize(gray1, big, interpolation=cv2.INTER_LINEAR)
        flow = self._passes(gray0, gray1)
        if self.upsample == 1:
            return flow
        return cv2.resize(flow, (w, h), interpolation=cv2.INTER_AREA) / np.float32(self.upsample)

    def _passes(self, gray0: np.ndarray, gray1: np.ndarray) -> np.ndarray:
        """DIS flow ``(H,W,2)`` of a gray pair, refined by ``passes - 1`` residual passes on the warped image."""
        import cv2

        engine = self._flow_engine()
        flow = engine.calc(gray0, gray1, None)
        if self.passes == 1:
            return flow
        h, w = gray0.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        for _ in range(self.passes - 1):
            warped = cv2.remap(gray1, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            flow = flow + engine.calc(gray0, warped, None)
        return flow

    @torch.no_grad()
    def forward(self, img0: torch.Tensor, img1: torch.Tensor) -> torch.Tensor:
        g0, g1 = self.to_gray_u8(img0), self.to_gray_u8(img1)
        flows = np.stack([self._flow(a, b) for a, b in zip(g0, g1)])  # (B,H,W,2)
        return torch.from_numpy(flows).permute(0, 3, 1, 2).to(device=img0.device, dtype=torch.float32)
