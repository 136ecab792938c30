"""``Client`` (the server), ``Job`` (one job) and ``sweep`` (a cartesian batch of jobs)."""

from __future__ import annotations

import copy
import itertools
import json
import time
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
from tqdm.auto import tqdm

from client.errors import JobFailed, raise_for

if TYPE_CHECKING:
    import xarray

FINISHED = ("successful", "failed", "dismissed")
SceneLike = Any  # engine.Scene, a dict, or the path of a TOML / JSON file


def _scene_dict(scene: SceneLike) -> dict[str, Any]:
    """Any scene form as a plain dict (an ``engine.Scene`` is dumped the way it is stored)."""
    if hasattr(scene, "model_dump"):
        return scene.model_dump(mode="json", exclude_none=True)
    if isinstance(scene, Mapping):
        return copy.deepcopy(dict(scene))
    path = Path(scene)
    if path.suffix.lower() == ".json":
        return json.loads(path.read_text())
    return tomllib.loads(path.read_text())


def _with(data: dict[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` with ``key.path`` values set (integer parts index lists); the same rule
    as ``engine.scene.set_values``, kept here so that the client does not import the engine."""
    out = copy.deepcopy(data)
    for key, value in params.items():
        *parents, last = key.split(".")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out


@dataclass
class SweepPoint:
    """One point of a sweep: its parameters, its job and (once gathered) its summary."""

    params: dict[str, Any]
    job: Job
    result: dict[str, Any] | None = None
    error: str | None = None


class Client:
    """The job server at ``url``. Connection errors are retried for ``retry_for`` seconds
    (a POST only when nothing was sent), so a server restart does not break a ``wait``."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        *,
        timeout: float = 30.0,
        retry_for: float = 60.0,
    ) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.retry_for = retry_for
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=self.headers, timeout=timeout)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, *, idempotent: bool = True, **kw: Any) -> Any:
        """One call of the API; raises the typed errors of ``client.errors`` for 4xx."""
        deadline = time.monotonic() + self.retry_for
        pause = 0.2
        while True:
            try:
                response = self._http.request(method, path, **kw)
            except httpx.TransportError as exc:
                unsent = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)
                if not (idempotent or unsent) or time.monotonic() + pause > deadline:
                    raise
            else:
                if response.status_code not in (502, 503, 504) or not idempotent:
                    raise_for(response)
                    return response
                if time.monotonic() + pause > deadline:
                    raise_for(response)
            time.sleep(pause)
            pause = min(2 * pause, 5.0)

    def health(self) -> dict[str, Any]:
        return self.request("GET", "/health").json()

    def submit(self, scene: SceneLike) -> Job:
        """Queue a scene (``engine.Scene``, dict, or a TOML / JSON file path)."""
        if isinstance(scene, str | Path) and Path(scene).suffix.lower() != ".json":
            body = {
                "content": Path(scene).read_bytes(),
                "headers": {"Content-Type": "application/toml"},
            }
        else:
            body = {"json": _scene_dict(scene)}
        info = self.request("POST", "/jobs", idempotent=False, **body).json()
        return Job(self, info["id"], info)

    def job(self, job_id: str) -> Job:
        return Job(self, job_id)

    def jobs(self, status: str | Sequence[str] | None = None, limit: int = 100) -> list[Job]:
        params: dict[str, Any] = {"limit": limit}
        if status is not None:
            params["status"] = [status] if isinstance(status, str) else list(status)
        listed = self.request("GET", "/jobs", params=params).json()["jobs"]
        return [Job(self, info["id"], info) for info in listed]

    def sweep(
        self,
        base_scene: SceneLike,
        grid: Mapping[str, Sequence[Any]],
        *,
        progress: bool = True,
        wait: bool = True,
        poll_s: float = 0.5,
    ) -> list[SweepPoint]:
        """Submit every combination of ``grid`` ({"flow.bulk_velocity": [...], ...}) over the
        base scene; with ``wait``, gather the summaries (a failed point carries its error)."""
        base = _scene_dict(base_scene)
        keys = list(grid)
        points = []
        for values in itertools.product(*(grid[k] for k in keys)):
            params = dict(zip(keys, values, strict=True))
            points.append(SweepPoint(params, self.submit(_with(base, params))))
        if not wait:
            return points
        with tqdm(total=len(points), desc="sweep", unit="job", disable=not progress) as bar:
            pending = list(points)
            while pending:
                for point in list(pending):
                    if point.job.status() in FINISHED:
                        pending.remove(point)
                        self._gather(point)
                        bar.update()
                if pending:
                    time.sleep(poll_s)
        return points

    @staticmethod
    def _gather(point: SweepPoint) -> None:
        try:
            point.result = point.job.result()
        except JobFailed as exc:
            point.error = str(exc)


class Job:
    """One job of the server: its status, progress, results and store."""

    def __init__(self, client: Client, job_id: str, info: dict[str, Any] | None = None) -> None:
        self.client, self.id = client, job_id
        self._info = info

    def __repr__(self) -> str:
        status = self._info["status"] if self._info else "?"
        return f"Job({self.id!r}, {status})"

    @property
    def url(self) -> str:
        return f"{self.client.url}/jobs/{self.id}"

    @property
    def store_url(self) -> str:
        return f"{self.url}/store"

    def info(self) -> dict[str, Any]:
        """The whole status document (progress, step, t*, ETA, message, links)."""
        self._info = self.client.request("GET", f"/jobs/{self.id}").json()
        return self._info

    def status(self) -> str:
        """``accepted``, ``running``, ``successful``, ``failed`` or ``dismissed``."""
        return self.info()["status"]

    def wait(
        self, progress: bool = True, timeout: float | None = None, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Block until the job ends (with a progress bar); returns its last status."""
        deadline = None if timeout is None else time.monotonic() + timeout
        name = (self._info or {}).get("name", self.id[:8])
        with tqdm(total=100, desc=name, unit="%", disable=not progress) as bar:
            while True:
                info = self.info()
                bar.n = info["progress"]
                bar.set_postfix(
                    status=info["status"],
                    step=info["step"],
                    t_star=f"{info['t_star']:.3g}",
                    eta_s=info["eta_s"],
                )
                if info["status"] in FINISHED:
                    return info
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"job {self.id} still {info['status']} after {timeout} s")
                time.sleep(poll_s)

    def result(self, timeout: float | None = None) -> dict[str, Any]:
        """The summary statistics; waits for the end; raises ``JobFailed`` if unsuccessful."""
        info = self.wait(progress=False, timeout=timeout)
        if info["status"] != "successful":
            raise JobFailed(self.id, info["status"], info["message"])
        return self.client.request("GET", f"/jobs/{self.id}/results").json()

    def open(self, group: str | None = None, **kwargs: Any) -> xarray.Dataset:
        """The job's store as an xarray Dataset read over HTTP (also while it grows)."""
        import xarray

        options = {"client_kwargs": {"headers": self.client.headers}}
        return xarray.open_zarr(
            self.store_url, group=group, consolidated=False, storage_options=options, **kwargs
        )

    def cancel(self) -> dict[str, Any]:
        """Cancel the job if queued or running (it stops within seconds), else dismiss it."""
        self._info = self.client.request("DELETE", f"/jobs/{self.id}").json()
        return self._info

    def events(self) -> Iterator[dict[str, Any]]:
        """The server-sent progress events, each a status document, until the job ends."""
        with self.client._http.stream("GET", f"/jobs/{self.id}/events", timeout=None) as r:
            if not r.is_success:
                r.read()
                raise_for(r)
            for line in r.iter_lines():
                if line.startswith("data:"):
                    yield json.loads(line[5:])


def sweep(
    base_scene: SceneLike,
    grid: Mapping[str, Sequence[Any]],
    *,
    url: str = "http://127.0.0.1:8000",
    token: str | None = None,
    progress: bool = True,
) -> list[SweepPoint]:
    """``Client(url, token).sweep(base_scene, grid)``: submit the batch, gather the results."""
    with Client(url, token) as c:
        return c.sweep(base_scene, grid, progress=progress)
