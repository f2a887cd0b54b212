"""The Redis snapshot store: one key per session, shared by every replica that reaches it
(the contract of :class:`fapc.server.snapshots.LocalDirStore`)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from urllib.parse import urlsplit, urlunsplit

from fapc.server.errors import SnapshotFenced, SnapshotStoreError
from fapc.server.snapshots import StoreSetup, check_id

log = logging.getLogger(__name__)

# Redis scripts: KEYS snapshot, owner key (_CLAIM: owner key, snapshot); ARGV as put/delete
# pass. _PUT and _DELETE return -1 when done, else the stored epoch (-2: not a number);
# _CLAIM the new one, and gives the snapshot (a resumed session's state until its new
# owner writes) the owner key's time to live again; _CLAIM_UNUSED (owner key, snapshot)
# 1 once it wrote epoch 1, 0 when either key exists.
_PUT = """
local current = tonumber(redis.call('GET', KEYS[2]) or '0') or -2
if current ~= tonumber(ARGV[2]) then return current end
local ttl = tonumber(ARGV[3])
if ttl > 0 then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ttl)
  redis.call('PEXPIRE', KEYS[2], ttl)
else
  redis.call('SET', KEYS[1], ARGV[1])
  redis.call('PERSIST', KEYS[2])  -- an expiry an expiring replica gave it: both last
end
return -1
"""
_DELETE = """
local current = tonumber(redis.call('GET', KEYS[2]) or '0') or -2
if current ~= tonumber(ARGV[1]) then return current end
redis.call('DEL', KEYS[1], KEYS[2])
return -1
"""
_CLAIM_UNUSED = """
if redis.call('EXISTS', KEYS[1], KEYS[2]) > 0 then return 0 end
local ttl = tonumber(ARGV[1])
if ttl > 0 then
  redis.call('SET', KEYS[1], 1, 'PX', ttl)
else
  redis.call('SET', KEYS[1], 1)
end
return 1
"""
_CLAIM = """
local epoch = redis.call('INCR', KEYS[1])
local ttl = tonumber(ARGV[1])
if ttl > 0 then
  redis.call('PEXPIRE', KEYS[1], ttl)
  redis.call('PEXPIRE', KEYS[2], ttl)
else
  redis.call('PERSIST', KEYS[1])
  redis.call('PERSIST', KEYS[2])
end
return epoch
"""


class RedisStore:
    """One Redis key per session (``prefix + id``) and its epoch (``prefix + "owner:" +
    id``), expiring together ``ttl_s`` after the last write or claim (0: never). The epoch
    check and the write are one Lua script: atomic on a single Redis (not a cluster)."""

    def __init__(self, url: str, *, prefix: str = "fapc:snapshot:", ttl_s: float = 0.0,
                 timeout_s: float = 5.0):
        import redis  # only servers that use Redis need the client installed

        self._errors = (redis.RedisError, OSError)
        self.url = url
        self.prefix = prefix
        self.ttl_s = ttl_s
        self._ttl_ms = int(ttl_s * 1000)  # 0: no expiry
        self._redis = redis.Redis.from_url(url, socket_timeout=timeout_s,
                                           socket_connect_timeout=timeout_s)
        self._put = self._redis.register_script(_PUT)
        self._delete = self._redis.register_script(_DELETE)
        self._claim = self._redis.register_script(_CLAIM)
        self._claim_unused = self._redis.register_script(_CLAIM_UNUSED)
        self._max_blob: int | None = None  # proto-max-bulk-len, once setup() has read it

    def key(self, session_id: str) -> str:
        return self.prefix + check_id(session_id)

    def owner_key(self, session_id: str) -> str:
        return f"{self.prefix}owner:{check_id(session_id)}"

    def _fail(self, what: str, e: Exception) -> SnapshotStoreError:
        return SnapshotStoreError(f"snapshot store {self.describe()}: cannot {what}: {e}")

    def _not_epoch(self, session_id: str) -> SnapshotStoreError:
        return SnapshotStoreError(f"snapshot store {self.describe()}: "
                                  f"{self.owner_key(session_id)} is not an epoch")

    def _checked(self, session_id: str, epoch: int, answer: int) -> None:
        """Raise unless a _PUT/_DELETE ``answer`` says the write was done."""
        if answer == -2:
            raise self._not_epoch(session_id)
        if answer != -1:
            raise SnapshotFenced(self.describe(), session_id, epoch, int(answer))

    def _call(self, what: str, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``; a Redis or socket error is a store error: cannot ``what``."""
        try:
            return fn(*args, **kwargs)
        except self._errors as e:
            raise self._fail(what, e) from None

    def claim(self, session_id: str) -> int:
        keys = [self.owner_key(session_id), self.key(session_id)]
        return int(self._call(f"claim {session_id}", self._claim, keys=keys,
                              args=[self._ttl_ms]))

    def claim_unused(self, session_id: str) -> bool:
        # neither an epoch nor a snapshot (one written before fencing has no epoch)
        keys = [self.owner_key(session_id), self.key(session_id)]
        return bool(self._call(f"claim {session_id}", self._claim_unused, keys=keys,
                               args=[self._ttl_ms]))

    def current(self, session_id: str) -> int:
        value = self._call(f"read the epoch of {session_id}", self._redis.get,
                           self.owner_key(session_id))
        epoch = _epoch(value)
        if epoch is None:
            raise self._not_epoch(session_id)
        return epoch

    def currents(self, session_ids: Sequence[str]) -> list[int | None]:
        if not session_ids:
            return []
        values = self._call(f"read the epochs of {len(session_ids)} sessions",  # one MGET
                            self._redis.mget, [self.owner_key(s) for s in session_ids])
        return [_epoch(v) for v in values]

    def put(self, session_id: str, data: bytes, epoch: int) -> None:
        if self._max_blob is not None and len(data) > self._max_blob:
            raise SnapshotStoreError(
                f"snapshot store {self.describe()}: cannot write {session_id}: its "
                f"{len(data)} bytes are over the largest value this Redis takes "
                f"(proto-max-bulk-len {self._max_blob})")
        keys = [self.key(session_id), self.owner_key(session_id)]
        answer = self._call(f"write {session_id}", self._put, keys=keys,
                            args=[data, int(epoch), self._ttl_ms])
        self._checked(session_id, epoch, answer)

    def get(self, session_id: str, size: int = -1) -> bytes | None:
        key, what = self.key(session_id), f"read {session_id}"
        if size >= 0:  # GETRANGE answers b"" for a missing key
            return self._call(what, self._redis.getrange, key, 0, size - 1) or None
        return self._call(what, self._redis.get, key)

    def delete(self, session_id: str, epoch: int) -> None:
        keys = [self.key(session_id), self.owner_key(session_id)]
        answer = self._call(f"delete {session_id}", self._delete, keys=keys, args=[int(epoch)])
        self._checked(session_id, epoch, answer)

    def ping(self) -> None:
        """Raise :class:`SnapshotStoreError` unless the server answers."""
        self._call("reach the server", self._redis.ping)

    def setup(self) -> StoreSetup:
        """What this Redis's configuration means for the sessions (docs/sessions.md; nothing
        where CONFIG is refused, as on many managed services). From here on :meth:`put`
        refuses a blob over ``proto-max-bulk-len`` itself (Redis would drop the connection)."""
        import redis

        try:
            config = _text(self._redis.config_get("*"))
        except redis.ResponseError as e:  # CONFIG disabled or not permitted
            log.info("snapshot store %s: cannot read its configuration (%s); make sure it "
                     "persists its data and does not evict keys", self.describe(), e)
            return StoreSetup()
        except self._errors as e:
            raise self._fail("read its configuration", e) from None
        setup = redis_setup(config)
        self._max_blob = setup.max_blob_bytes
        return setup

    def describe(self) -> str:
        """The store for logs and error messages: its URL without the password."""
        return f"redis:{redacted(self.url)}"


def redis_setup(config: dict[str, str]) -> StoreSetup:
    """:meth:`RedisStore.setup` of a ``CONFIG GET *`` answer."""
    problems = []
    if config.get("appendonly", "no") == "no" and not config.get("save", "").strip():
        problems.append("persistence is off (appendonly no, save \"\"): a restart empties "
                        "it; turn on AOF (appendonly yes) or RDB snapshots (save)")
    policy = config.get("maxmemory-policy", "noeviction")
    if config.get("maxmemory", "0") != "0" and policy != "noeviction":
        problems.append(f"maxmemory-policy is {policy} with maxmemory "
                        f"{config['maxmemory']}: a full Redis evicts keys; set noeviction "
                        "(a full Redis then refuses the write, and the session goes on)")
    bulk = config.get("proto-max-bulk-len", "")
    return StoreSetup(tuple(problems), int(bulk) if bulk.isdigit() else None,
                      "proto-max-bulk-len")


def _text(config: dict) -> dict[str, str]:
    """A ``CONFIG GET`` answer with bytes or str keys and values -> str."""
    def text(v: bytes | str) -> str:
        return v.decode() if isinstance(v, bytes) else str(v)
    return {text(k): text(v) for k, v in config.items()}


def redacted(url: str) -> str:
    """``url`` with any password in it replaced by ``***``."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    user = parts.username or ""
    host = parts.netloc.rpartition("@")[2]
    return urlunsplit(parts._replace(netloc=f"{user}:***@{host}"))


def _epoch(value: bytes | None) -> int | None:
    """A stored owner key's epoch (absent: 0, never claimed); None when it is not one."""
    value = value or b"0"
    return int(value) if value.isdigit() else None
