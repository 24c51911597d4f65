"""Drivers' ids as the wire carries them (`EVStatus.driver_id`): one key-expression chunk, or a stable hash.

A driver's id comes from a sessions file (ACN's `userID`: digits) or a station's id token (an RFID card's UID,
an ISO 15118 contract id such as `DE*ABC*C123456*7`, a 2.0.1 idToken of up to 36 characters of any kind, a 1.6
idTag of up to 20). The wire takes the ids' alphabet (`common.wire.messages.Id`: 1–128 of A-Z a-z 0-9 _ . : @ + =
-); what does not fit it, or a protocol's length limit, is sent as `h-` and the first 16 hex digits of its
SHA-256 (*our choice*): the same driver gets the same id every stay (so the driver model still knows them),
the id is never cut into another driver's, and 18 characters fit every limit (1.6's 20). 64 bits: two drivers
of a site share one with odds of about n² / 2⁶⁵.

A driver's id is case-insensitive, as OCPP's id tokens are (1.6's idTag is a CiString20Type, 2.0.1's idToken
"is case insensitive"): a card one station reads as `04A2B3C4` and another as `04a2b3c4` is one driver, so an
id is taken in lower case (`str.casefold`) before it is checked or hashed, a file's user ids as a station's
tokens (a replayed site's history and its live stations name the same drivers alike).
"""

from __future__ import annotations

import hashlib
import re

MAX_DRIVER_ID = 128  # the wire's id length
# The alphabet of `common.wire.messages._ID_PATTERN` (tests/wire/test_driver_id.py holds the two together).
_KEY_RE = re.compile(r"[A-Za-z0-9_.:@+=-]+")
HASH_PREFIX = "h-"


def driver_key(text: str | None, max_len: int = MAX_DRIVER_ID) -> str | None:
    """`text` as a driver id of at most `max_len` characters: itself in lower case where it fits the wire's
    alphabet and the length, else the stable hash of that; None (and an empty token: no driver) stays None."""
    if not text:
        return None
    text = token_key(text)
    if len(text) <= min(max_len, MAX_DRIVER_ID) and _KEY_RE.fullmatch(text):
        return text
    return HASH_PREFIX + hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:16]


def token_key(token: str) -> str:
    """An id token as the site compares it (case-insensitive, as OCPP's are): in lower case."""
    return token.casefold()
