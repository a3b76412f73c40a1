"""The network sink for one ``--osc TARGET --protocol P`` pair."""
from __future__ import annotations

from anytalk_rt.runtime.sinks.base import Sink, Warn, parse_target, stderr_warn
from anytalk_rt.runtime.sinks.ifacialmocap import IFacialMocapSink
from anytalk_rt.runtime.sinks.livelink import LiveLinkSink
from anytalk_rt.runtime.sinks.osc import OscSink
from anytalk_rt.runtime.sinks.vmc import VmcSink


def make_network_sink(protocol: str, target: str, fps: float, *, bundle: bool = True,
                      vmc_shapes: str = "both", osc_mode: str = "per-shape",
                      osc_address: str | None = None, livelink_subject: str = "AnyTalk",
                      livelink_device: str | None = None, vts_map: str | None = None,
                      vts_weight: float = 1.0, vts_face_found: bool = False,
                      warn: Warn = stderr_warn) -> Sink:
    """Build the sink for one ``--osc TARGET --protocol P`` pair."""
    host, port = parse_target(target, protocol)
    if protocol == "vmc":
        return VmcSink(host, port, bundle=bundle, shapes=vmc_shapes, warn=warn)
    if protocol == "osc":
        return OscSink(host, port, mode=osc_mode, address=osc_address, bundle=False, warn=warn)
    if protocol == "ifacialmocap":
        return IFacialMocapSink(host, port, warn=warn)
    if protocol == "vtubestudio":
        # websockets is optional (extra [vtubestudio]): imported only when this target is asked for
        from anytalk_rt.runtime.sinks.vtubestudio import VtubeStudioSink

        return VtubeStudioSink(host, port, map_path=vts_map, weight=vts_weight,
                               face_found=vts_face_found, warn=warn)
    return LiveLinkSink(host, port, fps=fps, subject=livelink_subject,
                        device_id=livelink_device, warn=warn)
