"""Reliability and security checks: malformed-log corpus, crash consistency, gate fault injection,
safety-filter properties, safe checkpoints, soak and determinism. `llpl check` prints their figures."""
