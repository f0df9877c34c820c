"""rnrdp_server: the long-lived policy server (``rnrdp-serve``).

* :mod:`rnrdp_server.engine` -- sessions (one ``B = 1`` policy state each) and one batching
  worker thread per served model; transport-neutral API.
* :mod:`rnrdp_server.http_app` -- HTTP (FastAPI schema + a lean ASGI path for acts);
  :mod:`rnrdp_server.http_conn` -- the deadline on request heads, under uvicorn.
* :mod:`rnrdp_server.zenoh_transport` -- the same API as Zenoh queryables.
* :mod:`rnrdp_server.auth` -- API keys: the keys file, who a key belongs to, 401s.
* :mod:`rnrdp_server.validate`, :mod:`rnrdp_server.schemas` -- request checks and the
  OpenAPI models; :mod:`rnrdp_server.metrics` -- Prometheus.
* :mod:`rnrdp_server.config`, :mod:`rnrdp_server.cli` -- ``--ckpt`` specs, limits, the CLI.
* :mod:`rnrdp_server.testing` -- tiny checkpoints and a real server subprocess for tests.

Wire format, routes, key expressions and error codes live in the client package
(:mod:`rnrdp_client.wire`, :mod:`rnrdp_client.protocol`) so both sides share them.
"""
