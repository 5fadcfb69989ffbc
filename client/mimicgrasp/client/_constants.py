"""Timeouts, retry counts and backoff bounds: one place."""

from __future__ import annotations

DEFAULT_URL = "http://127.0.0.1:8000"
CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 60.0  # a grasp is a full physics rollout
MAX_RETRIES = 3
BACKOFF_BASE_S = 0.25
BACKOFF_MAX_S = 8.0
RETRY_AFTER_CAP_S = 30.0
RETRY_STATUSES = frozenset({408, 409, 429, 500, 502, 503, 504})
# "false": the server knows a retry would fail the same way (a diverged simulation); "true":
# retry even a status not listed above.
SHOULD_RETRY_HEADER = "x-should-retry"
DEFAULT_CONCURRENCY = 4
