"""The live service: HTTP API, websocket stream, session engine, run store, 3D view.

One job per module:

* :mod:`.app` -- the FastAPI application (``create_app``), routes and error bodies;
* :mod:`.schema` -- the wire schema (pydantic models, ``wire_json_schema``);
* :mod:`.sessions` -- :class:`~.sessions.SessionManager`: settings, pacing, subscribers, limits;
* :mod:`.engine` -- where simulations are stepped (worker processes or a thread);
* :mod:`.spec` -- checking and building a session's simulation;
* :mod:`.buffer` -- the per-run ring of samples;
* :mod:`.stream` -- ``WS /ws/sessions/{id}``;
* :mod:`.auth`, :mod:`.limits`, :mod:`.config` -- token and Origin, bounds, settings;
* :mod:`.store`, :mod:`.runs_api` -- recorded runs (SQLite) and their API;
* :mod:`.viewer3d`, :mod:`.viewer3d_scene` -- the viser 3D view.

Nothing is imported here, so importing one part does not pull in the others.
"""
