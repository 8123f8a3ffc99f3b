"""``hoi-serve``: real-time control of many agents over WebSocket, with a live 3D viewer.

* :mod:`~hoi_controller.serve.protocol`: the versioned JSON messages (pydantic) and their schema;
* :mod:`~hoi_controller.serve.scenes`: the scenes sessions ask for, the viewer's coarse copy;
* :mod:`~hoi_controller.serve.ticker`: one batched engine step per 100 ms tick, the metrics;
* :mod:`~hoi_controller.serve.sessions`: sessions, limits, bounded send queues;
* :mod:`~hoi_controller.serve.app`: the FastAPI app (``/ws``, ``/``, ``/healthz``, ``/metrics``);
* :mod:`~hoi_controller.serve.cli`: ``hoi-serve`` and ``hoi-view``.
* :mod:`~hoi_controller.serve.loadgen`: load clients in a process of their own (soak test, bench).
"""
