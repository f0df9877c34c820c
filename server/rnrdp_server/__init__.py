"""rnrdp_server: the long-lived policy server (``rnrdp-serve``).

* :mod:`rnrdp_server.engine` -- the transport-neutral API (create, act, reset, delete, models)
  over the parts below; :mod:`rnrdp_server.sessions` -- the session table (one ``B = 1``
  policy state each), quotas, tombstones, the idle janitor;
  :mod:`rnrdp_server.scheduler` -- which jobs join the next forward (pure: no torch, no
  threads, time passed in); :mod:`rnrdp_server.executor` -- stacking, sharded forwards,
  warm-up; :mod:`rnrdp_server.worker` -- one worker thread per served model, one completion
  path; :mod:`rnrdp_server.replies` -- the reply dicts :mod:`rnrdp_server.schemas` documents.
* :mod:`rnrdp_server.http_app` -- HTTP (FastAPI schema + a lean ASGI path for acts);
  :mod:`rnrdp_server.http_conn` -- the deadline on request heads, under uvicorn.
* :mod:`rnrdp_server.zenoh_transport` -- the same API as Zenoh queryables.
* :mod:`rnrdp_server.auth` -- API keys: the keys file, who a key belongs to, 401s.
* :mod:`rnrdp_server.validate`, :mod:`rnrdp_server.schemas` -- request checks and the
  OpenAPI models; :mod:`rnrdp_server.metrics` -- Prometheus.
* :mod:`rnrdp_server.config` -- ``ServerConfig`` (engine, HTTP, Zenoh, models, device,
  precision), ``--ckpt`` specs, limits; :mod:`rnrdp_server.loading` -- checkpoints to served
  models (samplers, shared networks, precision, CUDA graphs); :mod:`rnrdp_server.cli` --
  ``rnrdp-serve``: argv to a config, then load and serve.
* :mod:`rnrdp_server.testing` -- tiny checkpoints and a real server subprocess for tests.

Wire format, routes, key expressions and error codes live in the client package
(:mod:`rnrdp_client.wire`, :mod:`rnrdp_client.protocol`) so both sides share them.
"""
