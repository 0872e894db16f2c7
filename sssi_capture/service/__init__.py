"""The sssi-capture daemon (``daemon.py``), its wire protocol (``protocol.py``), settings
(``config.py``), Python client (``client.py``) and deployment files (``sssi-capture.service``,
``example.toml``)."""

#: The wire protocol's version (``v`` in every message); here, so the client needs no pydantic.
PROTOCOL_VERSION = 1
