"""The points of a sweep (a cartesian batch of jobs) and their table."""

from __future__ import annotations

import html
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas

    from pipebed.client.jobs import Job


@dataclass
class SweepPoint:
    """One point of a sweep: its parameters, its job and (once gathered) its summary."""

    params: dict[str, Any]
    job: Job
    result: dict[str, Any] | None = None
    error: str | None = None


def _flat(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, Mapping):
        for key, item in value.items():
            _flat(f"{prefix}.{key}" if prefix else str(key), item, out)
    else:
        out[prefix] = value


class Sweep(list[SweepPoint]):
    """The points of a sweep (a list), with a table of them: ``to_dataframe()`` and, in
    Jupyter, an HTML table."""

    def rows(self) -> list[dict[str, Any]]:
        """One flat dict per point: the parameters, the job, then the summary
        (``mean.flow_rate``, ``darcy_friction_factor``, ...)."""
        out = []
        for point in self:
            row: dict[str, Any] = dict(point.params)
            info = point.job._info or {}
            row.update(job=point.job.id, status=info.get("status"), error=point.error)
            _flat("", point.result or {}, row)
            out.append(row)
        return out

    def to_dataframe(self) -> pandas.DataFrame:
        """The points as a pandas DataFrame, one row per point."""
        import pandas

        return pandas.DataFrame(self.rows())

    def _repr_html_(self) -> str:
        rows = self.rows()
        columns = list(dict.fromkeys(key for row in rows for key in row))
        head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
        body = "".join(
            "<tr>" + "".join(f"<td>{html_cell(row.get(c))}</td>" for c in columns) + "</tr>"
            for row in rows
        )
        return (
            f"<div><b>sweep</b> of {len(self)} jobs"
            f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>"
        )


def html_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape(str(value))
