"""The service that replaces MON30 and TRACE30: `hil serve`, a FastAPI application holding one
rig, the run sessions on it, their traces and the run history (docs/service.md)."""
