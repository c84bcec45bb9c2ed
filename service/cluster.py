"""Scale-out: which instance owns a plant, who owns what now, and the HTTP answer for a
plant owned elsewhere (docs/service.md, Scale-out).

The rule (:func:`owner_by_rule`): a plant named in ``cluster.assign`` belongs to the
instance named there; any other plant to the instance of highest rendezvous weight,
the first 8 bytes of SHA-256 over ``instance + "\\0" + plant`` read as a big-endian
integer (ties, never seen, to the smaller name). Adding or removing an instance moves
only the plants that it gains or had. With no ``cluster.instances`` the one instance
owns every plant and nothing here touches zenoh.

Discovery is zenoh's: an instance declares the liveliness token
``wncs/@owner/{plant}/{instance}`` for each plant it serves and
``wncs/@instance/{instance}`` for itself, and answers the query
``wncs/@instance/{instance}`` with its HTTP address. ``@owner`` and ``@instance`` are
verbatim chunks: no wildcard matches them (``wncs/**`` does not), so the plants' key
space, its subscribers and ACL rules never see these keys, and the keys must be named
as they are. :class:`Cluster` keeps the view from a liveliness subscriber (its callback
only updates a dict) and :class:`ClusterRedirect` answers 307 for a plant that another
instance holds. Imports nothing of the simulator.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import threading
from urllib.parse import parse_qs

from .config import Settings
from .schemas import PLANT_ID

log = logging.getLogger("service.cluster")

OWNER_KEY = "wncs/@owner/{plant}/{instance}"
INSTANCE_KEY = "wncs/@instance/{instance}"
_PLANT = re.compile(PLANT_ID)


class ClusterError(ValueError):
    """A scale-out setting that cannot work; the message names the fix."""


def weight(instance: str, plant_id: str) -> int:
    """The rendezvous weight of ``plant_id`` on ``instance``."""
    digest = hashlib.sha256(f"{instance}\0{plant_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big")


def owner_by_rule(plant_id: str, instances, assign=None) -> str:
    """The instance that owns ``plant_id``: ``assign``'s, else the highest weight."""
    if assign and plant_id in assign:
        return assign[plant_id]
    return max(sorted(instances), key=lambda i: weight(i, plant_id))


def default_url(host: str, port: int) -> str:
    import socket

    if host in ("", "0.0.0.0", "::"):
        host = socket.getfqdn()
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


class Cluster:
    """This instance's place in the cluster: the rule, and the view of the tokens."""

    def __init__(self, settings: Settings):
        c = settings.cluster
        self.name = c.instance
        self.instances = tuple(c.instances) or (c.instance,)
        self.assign = dict(c.assign)
        self.sharded = c.sharded
        self.url = c.url or default_url(settings.host, settings.port)
        if self.sharded and not settings.zenoh.enabled:
            raise ClusterError("WNCS_CLUSTER__INSTANCES shards the plants over zenoh, which "
                               "is off: join the instances' network with --connect (a router) "
                               "or --listen (WNCS_ZENOH__ENABLED)")
        self._lock = threading.Lock()
        self._held: dict[str, set[str]] = {}  # plant -> instances with its token (not this one)
        self._urls: dict[str, str] = {self.name: self.url}
        self._tokens: dict[str, object] = {}
        self._decl: list = []
        self._session = None
        # what every instance of one cluster must agree on, compared at start
        self.rule = hashlib.sha256(json.dumps(
            {"instances": sorted(self.instances), "assign": sorted(self.assign.items())}
        ).encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ the rule
    def rule_owner(self, plant_id: str) -> str:
        return owner_by_rule(plant_id, self.instances, self.assign)

    def owns(self, plant_id: str) -> bool:
        """Whether the rule gives ``plant_id`` to this instance (always, unsharded)."""
        return not self.sharded or self.rule_owner(plant_id) == self.name

    # ------------------------------------------------------------------ zenoh
    def start(self, session) -> None:
        """Announce this instance and follow the others' plant tokens (sharded only).

        Refuses (:class:`ClusterError`) when an instance of the same name already answers
        on the network, or one that shards by other instances or assignments: either
        would put a plant on two instances, or send its requests back and forth."""
        self._session = session
        for info in self._infos(INSTANCE_KEY.format(instance="*")):
            if info["instance"] == self.name:
                raise ClusterError(f"an instance named {self.name} already answers on the "
                                   f"zenoh network ({info['url']}): give each instance its "
                                   "own WNCS_CLUSTER__INSTANCE (--instance)")
            if info.get("rule") != self.rule:
                raise ClusterError(f"instance {info['instance']} ({info['url']}) shards over "
                                   "other instances or assignments: start every instance with "
                                   "the same WNCS_CLUSTER__INSTANCES and WNCS_CLUSTER__ASSIGN")
        live = session.liveliness()
        key = INSTANCE_KEY.format(instance=self.name)
        self._decl = [
            session.declare_queryable(key, self._on_info),
            live.declare_subscriber(OWNER_KEY.format(plant="*", instance="*"), self._on_token,
                                    history=True),
            live.declare_token(key),
        ]

    def stop(self) -> None:
        for d in [*self._tokens.values(), *reversed(self._decl)]:
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._tokens, self._decl, self._session = {}, [], None

    def claim(self, plant_id: str) -> None:
        """Declare this instance the owner of ``plant_id`` (idempotent)."""
        if self._session is None or plant_id in self._tokens:
            return
        key = OWNER_KEY.format(plant=plant_id, instance=self.name)
        self._tokens[plant_id] = self._session.liveliness().declare_token(key)

    def release(self, plant_id: str) -> None:
        tok = self._tokens.pop(plant_id, None)
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # the session may be closing
                pass

    def _on_info(self, query) -> None:
        # answered on zenoh's thread: two constant strings, no controller touched
        try:
            query.reply(query.key_expr, json.dumps(
                {"instance": self.name, "url": self.url, "rule": self.rule}))
        finally:
            query.drop()

    def _on_token(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4:
            return
        plant, instance = parts[2], parts[3]
        if instance == self.name:
            return
        import zenoh

        with self._lock:
            holders = self._held.setdefault(plant, set())
            if sample.kind == zenoh.SampleKind.PUT:
                holders.add(instance)
            else:
                holders.discard(instance)
                if not holders:
                    del self._held[plant]

    # ------------------------------------------------------------------ the view
    def holder(self, plant_id: str) -> str | None:
        """Another instance that announces ``plant_id`` (the first by name), or None."""
        with self._lock:
            holders = self._held.get(plant_id)
            return min(holders) if holders else None

    def held(self) -> list[tuple[str, str]]:
        """Every (plant, instance) the other instances announce."""
        with self._lock:
            return sorted((p, i) for p, hs in self._held.items() for i in hs)

    async def url_of(self, instance: str) -> str | None:
        """The HTTP address of ``instance`` (asked once over zenoh, then remembered)."""
        url = self._urls.get(instance)
        if url is None and self._session is not None:
            await asyncio.to_thread(self._ask_urls, INSTANCE_KEY.format(instance=instance))
            url = self._urls.get(instance)
        return url

    def _ask_urls(self, key: str) -> None:
        for info in self._infos(key):
            if info["instance"] != self.name:
                self._urls[info["instance"]] = info["url"]

    def _infos(self, key: str, timeout: float = 1.0) -> list[dict]:
        """The answers of the instances' queryables on ``key``."""
        out = []
        for reply in self._session.get(key, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                info = json.loads(reply.ok.payload.to_bytes())
                out.append({"instance": str(info["instance"]), "url": str(info["url"]),
                            "rule": info.get("rule")})
            except (ValueError, KeyError, TypeError):
                log.warning("instance info on %s is not one", reply.ok.key_expr)
        return out

    async def listing(self, local) -> list[dict]:
        """Every plant, its owner and the owner's HTTP address: ``local`` (this instance's
        plants) and what the other instances announce."""
        pairs = [(p, self.name) for p in local] + self.held()
        if any(i not in self._urls for _, i in pairs) and self._session is not None:
            await asyncio.to_thread(self._ask_urls, INSTANCE_KEY.format(instance="*"))
        return [{"plant": p, "owner": i, "url": self._urls.get(i)} for p, i in sorted(pairs)]


# ---------------------------------------------------------------------- HTTP
# The routes that name a plant, with the methods they have: a request for a plant that
# another instance holds is redirected there; anything else (another method, a plant id
# that is not one, a plant nobody holds) is answered here (405, 422, 404).
REDIRECTED = (
    ("/step", ("POST",)),
    ("/v1/plants/{plant_id}", ("PUT", "GET", "DELETE")),
    ("/v1/plants/{plant_id}/step", ("POST",)),
    ("/v1/plants/{plant_id}/reset", ("POST",)),
    ("/v1/plants/{plant_id}/state", ("GET",)),
    ("/v1/model", ("GET",)),
)
_ROUTES = [(re.compile("^" + path.replace("{plant_id}", "(?P<plant>[^/]+)") + "$"),
            frozenset(methods)) for path, methods in REDIRECTED]


def plant_of(scope) -> str | None:
    """The plant a request names, or None for a request this module leaves alone."""
    path, method = scope["path"], scope["method"]
    for pattern, methods in _ROUTES:
        m = pattern.match(path)
        if m is None:
            continue
        if method not in methods:
            return None
        if "plant" in m.groupdict():
            plant = m["plant"]
        elif path == "/step":
            plant = "default"
        else:  # /v1/model?plant=
            plant = parse_qs(scope.get("query_string", b"").decode("latin-1")).get(
                "plant", ["default"])[-1]
        return plant if _PLANT.match(plant) else None
    return None


class ClusterRedirect:
    """ASGI middleware (outermost): 307 to the owner for a plant another instance holds,
    and for a ``PUT`` of a new plant that the rule gives to another instance."""

    def __init__(self, app, root):
        self.app = app
        self.root = root  # the FastAPI app, whose state holds the services

    async def __call__(self, scope, receive, send):
        svc = getattr(self.root.state, "svc", None) if scope["type"] == "http" else None
        cluster = None if svc is None else svc.cluster
        if cluster is None or not cluster.sharded:
            return await self.app(scope, receive, send)
        plant = plant_of(scope)
        if plant is None or plant in svc.plants:
            return await self.app(scope, receive, send)
        owner = cluster.holder(plant)
        if owner is None and scope["method"] == "PUT" and not cluster.owns(plant):
            owner = cluster.rule_owner(plant)  # a new plant goes where the rule puts it
        if owner is None:
            return await self.app(scope, receive, send)  # nobody holds it: 404 here
        url = await cluster.url_of(owner)
        if url is None:
            return await _answer(send, 503, f"plant {plant} belongs to instance {owner}, "
                                 "which does not answer over zenoh", [])
        location = url.rstrip("/") + scope.get("raw_path", scope["path"].encode()).decode(
            "latin-1")
        if scope.get("query_string"):
            location += "?" + scope["query_string"].decode("latin-1")
        await _answer(send, 307, f"plant {plant} is served by instance {owner}",
                      [(b"location", location.encode("latin-1"))])


async def _answer(send, status: int, detail: str, headers: list) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), *headers,
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def document_redirects(schema: dict) -> dict:
    """The 307 (and the 503 of an owner that does not answer) of every redirected
    operation, in the OpenAPI schema."""
    for path, methods in REDIRECTED:
        ops = schema.get("paths", {}).get(path, {})
        for method in methods:
            op = ops.get(method.lower())
            if op is None:
                continue
            responses = op.setdefault("responses", {})
            responses["307"] = {
                "description": "The plant is served by another instance (scale-out): the "
                "same request to the owner, at Location.",
                "headers": {"Location": {"schema": {"type": "string"},
                                         "description": "The same path on the owner."}},
                "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/Error"}}},
            }
            responses.setdefault("503", {
                "description": "The service is starting, or the plant's owner does not "
                "answer.", "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/Error"}}}})
    return schema
