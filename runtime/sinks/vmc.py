"""VMC sink: blendshapes over OSC/UDP for VRM applications (VSeeFace, Warudo, VNyan).

``/VMC/Ext/Blend/Val ,sf name value`` per shape, then ``/VMC/Ext/Blend/Apply``; default
127.0.0.1:39539. Shapes sent (``vmc_shapes``): ``vrm`` = the VRM0 presets
(:mod:`anytalk_rt.runtime.sinks.vrm0`), ``arkit`` = the 52 ARKit names in PascalCase
(perfect sync), ``both`` (default). With bundling on (default) one frame is one OSC
bundle (time tag "immediately") holding all Val messages then Apply; with bundling off
each message is its own datagram, in the same order.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from anytalk_rt.arkit import ARKIT_52, pascal
from anytalk_rt.errors import AnyTalkError
from anytalk_rt.filters import clip_unit
from anytalk_rt.runtime.sinks.base import DEFAULT_PORTS, Frame, UdpSink, Warn, is_arkit_layout, stderr_warn
from anytalk_rt.runtime.sinks.osc import FloatTemplate, bundle_parts, osc_message, osc_string
from anytalk_rt.runtime.sinks.vrm0 import vrm0_presets_list
from anytalk_rt.vrm_names import VMC_PRESETS, vrm_preset_name


class VmcSink(UdpSink):
    """VMC blendshapes: Val per shape, then Apply (see module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORTS["vmc"],
                 bundle: bool = True, shapes: str = "both", warn: Warn = stderr_warn):
        super().__init__(host, port, "vmc", warn)
        if shapes not in ("both", "vrm", "arkit"):
            raise AnyTalkError(f"--vmc-shapes {shapes!r}: choose both, vrm or arkit")
        self.bundle = bool(bundle)
        self.shapes = shapes
        self._apply = osc_message("/VMC/Ext/Blend/Apply")
        self.bind(ARKIT_52)

    def bind(self, shape_names: Sequence[str]) -> None:
        """ARKit frames: VRM0 presets and/or PascalCase ARKit; else the model's own names."""
        super().bind(shape_names)
        self.arkit = is_arkit_layout(shape_names)
        if self.arkit:
            self.use_vrm = self.shapes in ("both", "vrm")
            self.use_arkit = self.shapes in ("both", "arkit")
            self._cols = np.arange(len(ARKIT_52)) if self.use_arkit else np.zeros(0, np.int64)
            names = (list(VMC_PRESETS) if self.use_vrm else []) + \
                    ([pascal(n) for n in ARKIT_52] if self.use_arkit else [])
        else:
            self.use_vrm = self.use_arkit = False
            own = [vrm_preset_name(n) or n for n in shape_names]
            cols = [i for i, n in enumerate(shape_names)
                    if self.shapes != "vrm" or vrm_preset_name(n) is not None]
            if not cols:
                raise AnyTalkError("--vmc-shapes vrm: the model has no VRM preset shapes "
                                   f"({', '.join(shape_names[:6])}...); use --vmc-shapes both")
            self._cols = np.asarray(cols, dtype=np.int64)
            names = [own[i] for i in cols]
        self.names = names
        # Everything but the float is constant per shape: one template per datagram.
        self._prefix = [osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf") + osc_string(n)
                        for n in names]
        msgs = [[p, None] for p in self._prefix] + [[self._apply]]
        self._bundle_tmpl = FloatTemplate(bundle_parts(msgs))
        self._values = np.zeros(len(names), dtype=np.float32)

    def values(self, frame: Frame) -> np.ndarray:
        """The weights sent for ``frame``, aligned with :attr:`names`."""
        w = frame.weights
        v = self._values
        k = 0
        if self.use_vrm:
            v[:len(VMC_PRESETS)] = vrm0_presets_list(w.tolist())
            k = len(VMC_PRESETS)
        clip_unit(w[self._cols] if not (self.arkit and self.use_arkit) else w, v[k:])
        return v

    def value_list(self, frame: Frame) -> list[float]:
        """:meth:`values` as Python floats (the per-frame path: :meth:`FloatTemplate.pack`)."""
        w = frame.weights
        v = self._values
        if not self.use_vrm:
            clip_unit(w[self._cols] if not (self.arkit and self.use_arkit) else w, v)
            return v.tolist()
        k = len(VMC_PRESETS)
        clip_unit(w if self.use_arkit else w[self._cols], v[k:])
        return vrm0_presets_list(w.tolist()) + v[k:].tolist()

    def messages(self, frame: Frame) -> list[bytes]:
        """The encoded OSC messages for one frame (Val..., Apply)."""
        raw = self.values(frame).astype(">f4").tobytes()
        msgs = [p + raw[4 * k:4 * k + 4] for k, p in enumerate(self._prefix)]
        msgs.append(self._apply)
        return msgs

    def send(self, frame: Frame) -> None:
        if self.bundle:
            self.target.send(self._bundle_tmpl.pack(self.value_list(frame)))
        else:
            for m in self.messages(frame):
                self.target.send(m)
        self.frames += 1
