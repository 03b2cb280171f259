"""The control plane's REST API (FastAPI in the controller's event loop)."""
