"""``Client`` (the server), ``Job`` (one job) and ``sweep`` (a cartesian batch of jobs; its
points are ``sweeps.Sweep``)."""

from __future__ import annotations

import html
import itertools
import json
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import stamina
from httpx_sse import connect_sse
from tqdm.auto import tqdm

from pipebed.client.errors import JobFailed, NotFound, ServerUnavailable, raise_for
from pipebed.client.scenes import SceneLike, scene_dict, with_values
from pipebed.client.sweeps import Sweep, SweepPoint, html_cell

if TYPE_CHECKING:
    import xarray

FINISHED = ("successful", "failed", "dismissed")
STATUSES = ("accepted", "running", *FINISHED)
FIRST_CONTACT_S = 1.5
"""Before a server has answered once, refused connections are retried this long only."""
CONNECT_TIMEOUT_S = 3.0


class _Busy(Exception):
    """A 502-504 answer, retried like a transport error."""

    def __init__(self, response: httpx.Response) -> None:
        super().__init__(response.status_code)
        self.response = response


def _duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class Client:
    """The job server at ``url``.

    A server that has never answered is an error within a few seconds (``ServerUnavailable``,
    naming the URL and how to start one). Once it has answered, connection errors are retried
    for ``retry_for`` seconds (a POST only when nothing was sent), so that a server restart
    does not break a ``wait``."""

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
        self._http = httpx.Client(
            base_url=self.url,
            headers=self.headers,
            timeout=httpx.Timeout(timeout, connect=min(timeout, CONNECT_TIMEOUT_S)),
        )
        self._answered = False

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, *, idempotent: bool = True, **kw: Any) -> Any:
        """One call of the API; raises the typed errors of ``client.errors`` for 4xx.

        Retried with exponential back-off (``stamina``) within the retry window: a connection
        error always when nothing was sent, other transport errors and 502-504 answers when the
        call is idempotent."""
        window = self.retry_for if self._answered else min(self.retry_for, FIRST_CONTACT_S)

        def retryable(exc: Exception) -> bool:
            unsent = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)
            return unsent or (idempotent and isinstance(exc, httpx.TransportError | _Busy))

        try:
            for attempt in stamina.retry_context(
                on=retryable, attempts=None, timeout=window, wait_initial=0.2, wait_max=5.0,
                wait_jitter=0.1,
            ):
                with attempt:
                    response = self._http.request(method, path, **kw)
                    self._answered = True
                    if idempotent and response.status_code in (502, 503, 504):
                        raise _Busy(response)
        except _Busy as busy:
            response = busy.response
        except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
            raise ServerUnavailable(self.url, str(exc) or type(exc).__name__) from exc
        raise_for(response)
        return response

    def health(self) -> dict[str, Any]:
        return self.request("GET", "/health").json()

    def submit(self, scene: SceneLike, set: Mapping[str, Any] | None = None) -> Job:
        """Queue a scene (``engine.Scene``, dict, or a TOML / JSON file path).

        ``set`` overrides keys by their path, like the CLI's ``--set``:
        ``submit("scenes/first.toml", set={"numerics.cells_per_diameter": 8})``."""
        if set:
            body: dict[str, Any] = {"json": with_values(scene_dict(scene), set)}
        elif isinstance(scene, str | Path) and Path(scene).suffix.lower() != ".json":
            body = {
                "content": Path(scene).read_bytes(),
                "headers": {"Content-Type": "application/toml"},
            }
        else:
            body = {"json": scene_dict(scene)}
        info = self.request("POST", "/jobs", idempotent=False, **body).json()
        return Job(self, info["id"], info)

    def job(self, job_id: str) -> Job:
        """The job ``job_id``; ``NotFound`` naming it if the server has no such job."""
        job = Job(self, job_id)
        job.info()
        return job

    def jobs(self, status: str | Sequence[str] | None = None, limit: int = 100) -> list[Job]:
        """The jobs, newest first, optionally of some statuses only (``STATUSES``)."""
        params: dict[str, Any] = {"limit": limit}
        if status is not None:
            wanted = [status] if isinstance(status, str) else list(status)
            unknown = [s for s in wanted if s not in STATUSES]
            if unknown:
                raise ValueError(
                    f"unknown job status {', '.join(map(repr, unknown))}; a job is one of "
                    + ", ".join(STATUSES)
                )
            params["status"] = wanted
        listed = self.request("GET", "/jobs", params=params).json()["jobs"]
        return [Job(self, info["id"], info) for info in listed]

    def sweep(
        self,
        base_scene: SceneLike,
        grid: Mapping[str, Sequence[Any]],
        *,
        progress: bool = True,
        wait: bool = True,
    ) -> Sweep:
        """Submit every combination of ``grid`` ({"flow.bulk_velocity": [...], ...}) over the
        base scene; with ``wait``, gather the summaries (a failed point carries its error),
        following every job on one event stream."""
        base = scene_dict(base_scene)
        keys = list(grid)
        points = Sweep()
        for values in itertools.product(*(grid[k] for k in keys)):
            params = dict(zip(keys, values, strict=True))
            points.append(SweepPoint(params, self.submit(with_values(base, params))))
        if not wait:
            return points
        by_id = {point.job.id: point for point in points}
        with tqdm(total=len(points), desc="sweep", unit="job", disable=not progress) as bar:
            while by_id:
                for info in self.events(list(by_id)):
                    point = by_id.get(info["id"])
                    if point is not None and info["status"] in FINISHED:
                        point.job._info = info
                        self._gather(by_id.pop(info["id"]))
                        bar.update()
        return points

    def events(self, job_ids: Sequence[str]) -> Iterator[dict[str, Any]]:
        """Server-sent events of several jobs on one connection (``GET /jobs/events``): each
        job's status document each time it changes, until all have ended. A dropped stream
        is opened again within the retry window (it starts with every job's current state)."""
        params = [("id", job_id) for job_id in job_ids]
        for attempt in stamina.retry_context(
            on=httpx.TransportError, attempts=None, timeout=self.retry_for, wait_initial=0.2,
            wait_max=5.0,
        ):
            with attempt, connect_sse(self._http, "GET", "/jobs/events", params=params,
                                      timeout=httpx.Timeout(None, connect=CONNECT_TIMEOUT_S)
                                      ) as source:
                if not source.response.is_success:
                    source.response.read()
                    raise_for(source.response)
                for sse in source.iter_sse():
                    if sse.data:  # a keep-alive comment after an event with an id
                        yield json.loads(sse.data)
                return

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

    def _repr_html_(self) -> str:
        """Jupyter: the job's last known status as a small table with a progress bar."""
        info = self._info or {}
        status = str(info.get("status", "?"))
        links = " · ".join(
            f'<a href="{html.escape(link["href"])}" target="_blank">{html.escape(link["rel"])}</a>'
            for link in info.get("links", [])
            if link.get("rel") in ("self", "results", "store", "view")
        )
        rows = [
            ("status", html.escape(status)),
            (
                "progress",
                f'<progress value="{info.get("progress", 0)}" max="100"></progress> '
                f"{info.get('progress', 0)} %, step {info.get('step', 0):,} of "
                f"{info.get('n_steps', 0):,}",
            ),
            ("t*", html_cell(info.get("t_star"))),
            ("wall time", _duration(info.get("wall_s"))),
            ("ETA", _duration(info.get("eta_s")) if status == "running" else ""),
            ("message", html.escape(str(info.get("message", "")))),
            ("links", links),
        ]
        body = "".join(
            f"<tr><th style='text-align:left'>{k}</th><td>{v}</td></tr>" for k, v in rows
        )
        name = html.escape(str(info.get("name", "")))
        return f"<div><b>job {html.escape(self.id)}</b> {name}<table>{body}</table></div>"

    @property
    def url(self) -> str:
        return f"{self.client.url}/jobs/{self.id}"

    @property
    def store_url(self) -> str:
        return f"{self.url}/store"

    def info(self) -> dict[str, Any]:
        """The whole status document (progress, step, t*, ETA, message, links)."""
        try:
            self._info = self.client.request("GET", f"/jobs/{self.id}").json()
        except NotFound as exc:
            raise NotFound(
                f"no job {self.id!r} on {self.client.url} (Client.jobs() lists the jobs there)",
                exc.status_code,
                exc.detail,
            ) from None
        return self._info

    def status(self) -> str:
        """``accepted``, ``running``, ``successful``, ``failed`` or ``dismissed``."""
        return self.info()["status"]

    def wait(
        self, progress: bool = True, timeout: float | None = None, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Block until the job ends (with a progress bar in steps, with the server's ETA);
        returns its last status."""
        deadline = None if timeout is None else time.monotonic() + timeout
        name = (self._info or {}).get("name", self.id[:8])
        bar_format = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} steps [{postfix}]"
        with tqdm(
            total=(self._info or {}).get("n_steps") or 1,
            desc=name,
            unit="step",
            bar_format=bar_format,
            disable=not progress,
        ) as bar:
            while True:
                info = self.info()
                bar.total = max(info["n_steps"], info["step"], 1)
                bar.n = bar.total if info["status"] == "successful" else info["step"]
                bar.set_postfix_str(_postfix(info), refresh=False)
                bar.refresh()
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

        info = self.info()
        if info["status"] in ("accepted", "dismissed"):
            raise NotFound(f"job {self.id} is {info['status']}: it has no store to open")

        options = {"client_kwargs": {"headers": self.client.headers}}
        return xarray.open_zarr(
            self.store_url, group=group, storage_options=options, **kwargs
        )

    def cancel(self) -> dict[str, Any]:
        """Cancel the job if queued or running (it stops within seconds), else dismiss it."""
        self._info = self.client.request("DELETE", f"/jobs/{self.id}").json()
        return self._info

    def events(self) -> Iterator[dict[str, Any]]:
        """The server-sent progress events, each a status document, until the job ends."""
        yield from self.client.events([self.id])


def _postfix(info: dict[str, Any]) -> str:
    status = info["status"]
    parts = [status, f"t*={info['t_star']:.3g}", f"{_duration(info['wall_s'])} elapsed"]
    if status == "running":
        parts.append(f"ETA {_duration(info['eta_s'])} (server)")
    message = str(info.get("message") or "")
    if message and status != "successful":
        parts.append(message if len(message) <= 40 else message[:39] + "…")
    return ", ".join(parts)


def sweep(
    base_scene: SceneLike,
    grid: Mapping[str, Sequence[Any]],
    *,
    url: str = "http://127.0.0.1:8000",
    token: str | None = None,
    progress: bool = True,
) -> Sweep:
    """``Client(url, token).sweep(base_scene, grid)``: submit the batch, gather the results."""
    with Client(url, token) as c:
        return c.sweep(base_scene, grid, progress=progress)
