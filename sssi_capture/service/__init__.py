"""The sssi-capture daemon (``daemon.py``), its wire protocol (``protocol.py``), settings
(``config.py``), Python client (``client.py``) and deployment files (``sssi-capture.service``,
``example.toml``)."""
