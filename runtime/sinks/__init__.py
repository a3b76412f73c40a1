"""Where live frames go, one module per protocol:

* :mod:`~anytalk_rt.runtime.sinks.base` — :class:`Frame`, the :class:`Sink` base class,
  UDP transport, default ports;
* :mod:`~anytalk_rt.runtime.sinks.vmc` — :class:`VmcSink` (VMC over OSC/UDP), with the
  VRM0 preset formulas in :mod:`~anytalk_rt.runtime.sinks.vrm0`;
* :mod:`~anytalk_rt.runtime.sinks.osc` — :class:`OscSink` and the OSC encoding;
* :mod:`~anytalk_rt.runtime.sinks.livelink` — :class:`LiveLinkSink` (Live Link Face UDP);
* :mod:`~anytalk_rt.runtime.sinks.ifacialmocap` — :class:`IFacialMocapSink` (iFacialMocap UDP text);
* :mod:`~anytalk_rt.runtime.sinks.vtubestudio` — :class:`VtubeStudioSink` (VTube Studio's
  websocket API, on its own thread), with :mod:`~anytalk_rt.runtime.sinks.vts_protocol`
  (messages, token store) and :mod:`~anytalk_rt.runtime.sinks.vts_map` (parameter table);
* :mod:`~anytalk_rt.runtime.sinks.csv` — :class:`CsvRecorder` (``live --record``);
* :mod:`~anytalk_rt.runtime.sinks.network` — :func:`make_network_sink`.
"""
