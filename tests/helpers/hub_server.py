"""A small Hugging Face Hub over real HTTP on 127.0.0.1, for end-to-end tests.

It serves the parts of the Hub API that ``huggingface_hub`` (2.x) calls to create a dataset
repository, commit to it (``preupload``, the LFS batch API with basic transfers, the ndjson
``commit`` endpoint, README YAML validation), branch and tag it, list it (``tree``, ``refs``,
``revision`` info) and download from it (``resolve/<rev>/<path>`` with HEAD, Range and, for LFS
files, a redirect to another origin standing for the CDN). Point the client at it with
``HF_ENDPOINT=<server.url>``.

Xet storage is not served (its CAS protocol is spoken by the ``hf_xet`` extension, not over
this API): clients must run with ``HF_HUB_DISABLE_XET=1``, which makes ``huggingface_hub`` use
the LFS protocol the Hub still accepts.

State lives in memory: ``server.repos[repo_id]`` holds every commit, so tests can check what
arrived, and ``server.requests`` logs (method, path, Authorization) of every request.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import yaml

_LFS_SUFFIXES = (".mcap", ".parquet", ".png", ".jpg", ".bin")
_COMMIT = re.compile(r"^[0-9a-f]{40}$")


def git_oid(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass(frozen=True)
class Blob:
    data: bytes
    lfs: bool

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.data).hexdigest()

    @property
    def oid(self) -> str:
        return git_oid(self.data)


@dataclass
class Repo:
    repo_id: str
    private: bool = False
    commits: dict[str, dict[str, Blob]] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)  # commit shas, oldest first
    branches: dict[str, str] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)

    def resolve(self, rev: str) -> str | None:
        if rev in self.branches:
            return self.branches[rev]
        if rev in self.tags:
            return self.tags[rev]
        return rev if rev in self.commits else None

    def commit(self, branch: str, files: dict[str, Blob], message: str) -> str:
        parent = self.branches.get(branch, "")
        sha = hashlib.sha1(f"{parent}{len(self.log)}{message}".encode()).hexdigest()
        self.commits[sha] = files
        self.messages[sha] = message
        self.log.append(sha)
        self.branches[branch] = sha
        return sha

    def files(self, rev: str = "main") -> dict[str, Blob]:
        return self.commits[self.resolve(rev) or ""]


class HubServer:
    """The server; ``token`` is the only token it accepts (writes and private repos)."""

    def __init__(self, token: str = "hf_test_token", page_size: int = 1000) -> None:
        self.token = token
        self.page_size = page_size
        self.repos: dict[str, Repo] = {}
        self.lfs: dict[str, bytes] = {}
        self.requests: list[tuple[str, str, str | None]] = []
        self.fail_commits_after: int | None = None  # answer 503 to commits after this many
        self.commits_seen = 0
        self.on_manifest: Callable[[HubServer, str], None] | None = None  # after a manifest GET
        self.lock = threading.RLock()
        handler = type("Handler", (_Handler,), {"hub": self})
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.port = self.httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.cdn = f"http://localhost:{self.port}/cdn"  # another origin for the client
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def start(self) -> HubServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    def put_file(self, repo_id: str, path: str, data: bytes, message: str = "edit") -> str:
        """Commit one file to ``main`` from the server side (another publisher)."""
        with self.lock:
            repo = self.repos[repo_id]
            blob = Blob(data, _is_lfs(path, data))
            if blob.lfs:
                self.lfs[blob.sha256] = data
            return repo.commit("main", {**repo.files("main"), path: blob}, message)


def _is_lfs(path: str, data: bytes) -> bool:
    if path.endswith(_LFS_SUFFIXES) or b"\0" in data[:512]:
        return True
    try:
        data[:512].decode("utf-8")
    except UnicodeDecodeError:
        return True
    return False


class _Reply(Exception):
    def __init__(self, status: int, body: Any = None, headers: dict[str, str] | None = None):
        super().__init__(status)
        self.status, self.body, self.headers = status, body, headers or {}


def _error(status: int, code: str, message: str, **headers: str) -> _Reply:
    return _Reply(
        status,
        {"error": message},
        {"X-Error-Code": code, "X-Error-Message": message, **headers},
    )


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    hub: HubServer

    def log_message(self, *args: object) -> None:
        pass

    # ------------------------------------------------------------ plumbing

    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            out = bytearray()
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip(), 16)
                if size == 0:
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass
                    return bytes(out)
                out += self.rfile.read(size)
                self.rfile.readline()
        return self.rfile.read(int(self.headers.get("Content-Length") or 0))

    def _send(self, status: int, body: Any = None, headers: dict[str, str] | None = None) -> None:
        if isinstance(body, bytes):
            data = body
        else:
            data = json.dumps(body).encode() if body is not None else b""
        self.send_response(status)
        headers = dict(headers or {})
        headers.setdefault("Content-Type", "application/json")
        for key, value in headers.items():
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)

    def _authorized(self) -> bool:
        return self.headers.get("Authorization") == f"Bearer {self.hub.token}"

    def _dispatch(self) -> None:
        hub = self.hub
        parsed = urllib.parse.urlsplit(self.path)
        with hub.lock:
            hub.requests.append((self.command, parsed.path, self.headers.get("Authorization")))
        body = self._body() if self.command in ("POST", "PUT") else b""
        segments = [urllib.parse.unquote(s) for s in parsed.path.split("/")[1:]]
        query = urllib.parse.parse_qs(parsed.query)
        try:
            status, payload, headers = self._route(segments, query, body)
        except _Reply as reply:
            status, payload, headers = reply.status, reply.body, reply.headers
        self._send(status, payload, headers)

    do_GET = do_HEAD = do_POST = do_PUT = _dispatch  # noqa: N815 - http.server's naming

    # ------------------------------------------------------------ routing

    def _repo(self, org: str, name: str, *, write: bool = False) -> Repo:
        repo = self.hub.repos.get(f"{org}/{name}")
        if repo is None or (repo.private and not self._authorized()):
            raise _error(
                401 if not self._authorized() else 404, "RepoNotFound", "Repository not found"
            )
        if write and not self._authorized():
            raise _error(401, "RepoNotFound", "Invalid credentials")
        return repo

    def _rev(self, repo: Repo, rev: str) -> str:
        sha = repo.resolve(rev)
        if sha is None:
            raise _error(404, "RevisionNotFound", f"Invalid rev id: {rev}")
        return sha

    def _route(
        self, seg: list[str], query: dict[str, list[str]], body: bytes
    ) -> tuple[int, Any, dict[str, str]]:
        hub, method = self.hub, self.command
        if seg[:1] == ["cdn"] and method in ("GET", "HEAD"):
            data = hub.lfs.get(seg[1])
            if data is None:
                raise _error(404, "EntryNotFound", "no such object")
            return self._content(data, {"ETag": f'"{seg[1]}"'})
        if seg[:1] == ["lfs-upload"] and method == "PUT":
            if hashlib.sha256(body).hexdigest() != seg[1]:
                raise _Reply(400, {"error": "sha256 mismatch"})
            with hub.lock:
                hub.lfs[seg[1]] = body
            return 200, {}, {}
        if seg[:1] == ["lfs-verify"] and method == "POST":
            oid = json.loads(body)["oid"]
            return (200, {}, {}) if oid in hub.lfs else (404, {"error": "missing"}, {})
        if seg == ["api", "repos", "create"] and method == "POST":
            return self._create(json.loads(body))
        if seg == ["api", "validate-yaml"] and method == "POST":
            return self._validate_yaml(json.loads(body)["content"])
        if len(seg) >= 4 and seg[0] == "datasets" and seg[2].endswith(".git") and method == "POST":
            repo = self._repo(seg[1], seg[2].removesuffix(".git"), write=True)
            return self._lfs_batch(json.loads(body))
        if len(seg) >= 6 and seg[0] == "datasets" and seg[3] == "resolve":
            repo = self._repo(seg[1], seg[2])
            return self._resolve(repo, seg[4], "/".join(seg[5:]))
        if len(seg) >= 4 and seg[:2] == ["api", "datasets"]:
            repo = self._repo(seg[2], seg[3])
            verb, rest = (seg[4] if len(seg) > 4 else ""), seg[5:]
            if verb in ("", "revision") and method == "GET":
                sha = self._rev(repo, rest[0] if rest else "main")
                files = repo.commits[sha]
                info = {"id": repo.repo_id, "sha": sha, "private": repo.private}
                info["siblings"] = [{"rfilename": p} for p in sorted(files)]
                return 200, info, {}
            if verb == "tree" and method == "GET":
                return self._tree(repo, rest[0], "/".join(rest[1:]), query)
            if verb == "refs" and method == "GET":
                refs = {
                    "branches": [_ref(n, "heads", c) for n, c in repo.branches.items()],
                    "converts": [],
                    "tags": [_ref(n, "tags", c) for n, c in repo.tags.items()],
                }
                return 200, refs, {}
            if not self._authorized():
                raise _error(401, "RepoNotFound", "Invalid credentials")
            if verb == "preupload" and method == "POST":
                return self._preupload(repo, rest[0], json.loads(body))
            if verb == "commit" and method == "POST":
                return self._commit(repo, rest[0], body)
            if verb == "branch" and method == "POST":
                payload = json.loads(body or b"{}")
                if rest[0] in repo.branches:
                    raise _Reply(409, {"error": "Reference already exists"})
                start = self._rev(repo, payload.get("startingPoint") or "main")
                repo.branches[rest[0]] = start
                return 200, {}, {}
            if verb == "tag" and method == "POST":
                payload = json.loads(body)
                if payload["tag"] in repo.tags:
                    raise _Reply(409, {"error": "Tag already exists"})
                repo.tags[payload["tag"]] = self._rev(repo, rest[0])
                return 200, {}, {}
        raise _Reply(404, {"error": f"not served: {method} /{'/'.join(seg)}"})

    # ------------------------------------------------------------ endpoints

    def _create(self, payload: dict[str, Any]) -> tuple[int, Any, dict[str, str]]:
        if not self._authorized():
            raise _error(401, "RepoNotFound", "Invalid credentials")
        repo_id = f"{payload['organization']}/{payload['name']}"
        url = {"url": f"{self.hub.url}/datasets/{repo_id}", "name": repo_id}
        with self.hub.lock:
            if repo_id in self.hub.repos:
                return 409, {"error": "You already created this dataset repo", **url}, {}
            repo = Repo(
                repo_id,
                private=payload.get("visibility") == "private" or bool(payload.get("private")),
            )
            repo.commit(
                "main", {".gitattributes": Blob(b"*.mcap filter=lfs\n", False)}, "initial commit"
            )
            self.hub.repos[repo_id] = repo
        return 200, url, {}

    def _validate_yaml(self, content: str) -> tuple[int, Any, dict[str, str]]:
        match = re.match(r"\A---\n(.*?)\n---\n", content, re.S)
        try:
            meta = yaml.safe_load(match.group(1)) if match else {}
        except yaml.YAMLError as exc:
            return 400, {"errors": [{"message": f"invalid YAML: {exc}"}]}, {}
        configs = (meta or {}).get("configs", [])
        if not isinstance(configs, list) or not all("config_name" in c for c in configs):
            return 400, {"errors": [{"message": "configs must be a list of named configs"}]}, {}
        return 200, {"warnings": []}, {}

    def _tree(
        self, repo: Repo, rev: str, under: str, query: dict[str, list[str]]
    ) -> tuple[int, Any, dict[str, str]]:
        sha = self._rev(repo, rev)
        files = repo.commits[sha]
        recursive = query.get("recursive", ["False"])[0].lower() == "true"
        prefix = f"{under}/" if under else ""
        entries: list[dict[str, Any]] = []
        folders: set[str] = set()
        for path in sorted(files):
            if not path.startswith(prefix):
                continue
            rest = path[len(prefix) :]
            parts = rest.split("/")
            for k in range(1, len(parts)):
                folders.add(prefix + "/".join(parts[:k]))
            if not recursive and len(parts) > 1:
                continue
            blob = files[path]
            entry: dict[str, Any] = {
                "type": "file",
                "oid": blob.oid,
                "size": len(blob.data),
                "path": path,
            }
            if blob.lfs:
                entry["lfs"] = {"oid": blob.sha256, "size": len(blob.data), "pointerSize": 134}
            entries.append(entry)
        for folder in sorted(folders):
            if recursive or "/" not in folder[len(prefix) :]:
                entries.append({"type": "directory", "oid": "0" * 40, "path": folder})
        cursor = int(query.get("cursor", ["0"])[0])
        page = entries[cursor : cursor + self.hub.page_size]
        headers = {}
        if cursor + self.hub.page_size < len(entries):
            where = f"{self.hub.url}{self.path.split('?')[0]}"
            nxt = f"{where}?recursive={recursive}&cursor={cursor + self.hub.page_size}"
            headers["Link"] = f'<{nxt}>; rel="next"'
        return 200, page, headers

    def _preupload(
        self, repo: Repo, rev: str, payload: dict[str, Any]
    ) -> tuple[int, Any, dict[str, str]]:
        files = repo.commits[self._rev(repo, rev)]
        out = []
        for item in payload["files"]:
            sample = base64.b64decode(item["sample"])
            lfs = _is_lfs(item["path"], sample)
            have = files.get(item["path"])
            oid = None if have is None else (have.sha256 if have.lfs else have.oid)
            out.append(
                {
                    "path": item["path"],
                    "uploadMode": "lfs" if lfs else "regular",
                    "shouldIgnore": False,
                    "oid": oid,
                }
            )
        return 200, {"files": out}, {}

    def _lfs_batch(self, payload: dict[str, Any]) -> tuple[int, Any, dict[str, str]]:
        objects = []
        for obj in payload["objects"]:
            item: dict[str, Any] = {"oid": obj["oid"], "size": obj["size"]}
            if obj["oid"] not in self.hub.lfs:
                item["authenticated"] = True
                item["actions"] = {
                    "upload": {"href": f"{self.hub.url}/lfs-upload/{obj['oid']}"},
                    "verify": {"href": f"{self.hub.url}/lfs-verify"},
                }
            objects.append(item)
        return (
            200,
            {"transfer": "basic", "objects": objects},
            {"Content-Type": "application/vnd.git-lfs+json"},
        )

    def _commit(self, repo: Repo, rev: str, body: bytes) -> tuple[int, Any, dict[str, str]]:
        hub = self.hub
        with hub.lock:
            if hub.fail_commits_after is not None and hub.commits_seen >= hub.fail_commits_after:
                raise _Reply(503, {"error": "Service temporarily unavailable"})
            if rev not in repo.branches:
                raise _error(404, "RevisionNotFound", f"Invalid rev id: {rev}")
            lines = [json.loads(line) for line in body.splitlines() if line.strip()]
            header = lines[0]["value"]
            files = dict(repo.files(rev))
            for line in lines[1:]:
                key, value = line["key"], line["value"]
                if key == "file":
                    data = base64.b64decode(value["content"])
                    files[value["path"]] = Blob(data, False)
                elif key == "lfsFile":
                    data = hub.lfs.get(value["oid"])
                    if data is None:
                        raise _Reply(422, {"error": f"LFS object {value['oid']} was not uploaded"})
                    files[value["path"]] = Blob(data, True)
                elif key == "deletedFile":
                    files.pop(value["path"], None)
                else:
                    raise _Reply(400, {"error": f"operation {key} not served"})
            sha = repo.commit(rev, files, header["summary"])
            hub.commits_seen += 1
        url = f"{hub.url}/datasets/{repo.repo_id}/commit/{sha}"
        return (
            200,
            {"success": True, "commitOid": sha, "commitUrl": url, "pullRequestUrl": None},
            {},
        )

    def _resolve(self, repo: Repo, rev: str, path: str) -> tuple[int, Any, dict[str, str]]:
        sha = self._rev(repo, rev)
        blob = repo.commits[sha].get(path)
        if blob is None:
            raise _error(404, "EntryNotFound", f"{path} not found", **{"X-Repo-Commit": sha})
        common = {"X-Repo-Commit": sha}
        if blob.lfs:
            common |= {"X-Linked-Etag": f'"{blob.sha256}"', "X-Linked-Size": str(len(blob.data))}
            location = f"{self.hub.cdn}/{blob.sha256}"
            return 302, b"", {**common, "Location": location, "ETag": f'"{blob.oid}"'}
        if path == "manifest.json" and self.command == "GET" and self.hub.on_manifest:
            callback, self.hub.on_manifest = self.hub.on_manifest, None
            callback(self.hub, repo.repo_id)
        return self._content(blob.data, {**common, "ETag": f'"{blob.oid}"'})

    def _content(self, data: bytes, headers: dict[str, str]) -> tuple[int, Any, dict[str, str]]:
        headers = {**headers, "Content-Type": "application/octet-stream", "Accept-Ranges": "bytes"}
        match = re.match(r"^bytes=(\d+)-(\d*)$", self.headers.get("Range", ""))
        if match:
            start = int(match.group(1))
            end = int(match.group(2)) if match.group(2) else len(data) - 1
            if start >= len(data):
                raise _Reply(416, b"", {"Content-Range": f"bytes */{len(data)}"})
            headers["Content-Range"] = f"bytes {start}-{end}/{len(data)}"
            return 206, data[start : end + 1], headers
        return 200, data, headers


def _ref(name: str, kind: str, commit: str) -> dict[str, str]:
    return {"name": name, "ref": f"refs/{kind}/{name}", "targetCommit": commit}
