"""`evfleet up --sites N [--routers M]`: a Zenoh router mesh and N sites over it, each its own lockstep run.

Router j listens on a loopback port and connects to routers 0 … j−1 (started before it), so the M routers form
one mesh (zenoh routes between routers; a router that comes back is reconnected to by the others). Site i lives
on router `i mod M` (its "home", or the one its entry names): its stations, PV feed and aggregator connect there,
each in its own key space `evfleet/<site>/…`, and each site runs its own lockstep, so every site's files equal
its own single-site run. A site with `failover` lists every router, home first: its clients move to the next
router when theirs goes (zenoh's client reconnection; docs/deploy.md).

The sites file (TOML or JSON) lists them, each with its own size, case, policy and any subset of the
configuration (`settings`, e.g. a `site.max_kw`); `--sites N` without a file makes N sites `site-0 …` of the
command's options, seeds `seed + i`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.model.config import Case, Config, ConfigError, parse_config
from common.wire.bus import SITE_PATTERN
from services.files import read_table, validation_line
from services.runner import UpOptions, local_endpoint, router_command, run_processes, site_commands

MAX_SITES = 100
MAX_ROUTERS = 16


class SiteEntry(BaseModel):
    """One site of the sites file. Unset fields take the command's options."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=SITE_PATTERN, description="The site, its key space evfleet/<name>/….")
    case: Case | None = None
    policy: str | None = Field(default=None, description="A baseline by name (or give `model`).")
    model: Path | None = Field(default=None, description="A trained model file (relative to the sites file).")
    seed: int | None = Field(default=None, ge=0)
    evs: int | None = Field(default=None, ge=1, le=1_000_000)
    batch: bool | None = Field(default=None, description="Columnar status and command batches.")
    settings: dict[str, Any] = Field(default_factory=dict, description="Any subset of the configuration, over "
                                     "--config (e.g. {site = {max_kw = 60}}).")
    router: int | None = Field(default=None, ge=0, lt=MAX_ROUTERS, description="Home router (default i mod M).")
    failover: bool = Field(default=False, description="List every router, home first: fail over between them.")

    @model_validator(mode="after")
    def _one_policy(self) -> SiteEntry:
        if self.policy is not None and self.model is not None:
            raise ValueError("give one of policy or model")
        return self


class SitesFile(BaseModel):
    """The sites of one `evfleet up --sites` run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    routers: int | None = Field(default=None, ge=1, le=MAX_ROUTERS, description="Routers of the mesh.")
    sites: list[SiteEntry] = Field(min_length=1, max_length=MAX_SITES)

    @model_validator(mode="after")
    def _unique(self) -> SitesFile:
        names = [s.name for s in self.sites]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"site {dup[0]!r} is listed twice")
        return self


def load_sites_file(path: Path) -> SitesFile:
    """Read a sites file (TOML or JSON); a bad one raises ConfigError with one line naming the file."""
    try:
        spec = SitesFile.model_validate(read_table(path))
    except ValueError as exc:  # a ValidationError is one too
        raise ConfigError(validation_line(path, exc) if isinstance(exc, ValidationError) else str(exc)) from None
    # Model paths are the file's neighbours, wherever the command runs.
    sites = [s if s.model is None or s.model.is_absolute() else s.model_copy(update={"model": path.parent / s.model})
             for s in spec.sites]
    return spec.model_copy(update={"sites": sites})


@dataclass
class MeshSite:
    """A site as it runs: its `up` options (its own out directory and configuration file) and its routers."""

    opts: UpOptions
    config: Config
    routers: list[int]

    @property
    def name(self) -> str:
        return self.opts.site


@dataclass
class Mesh:
    ports: list[int]
    sites: list[MeshSite]
    out: Path
    config_file: Path | None = None  # the command's --config: the routers' (a secure profile's users)
    timeout_s: float | None = None
    extra: dict[str, tuple[list[str], Path]] = field(default_factory=dict)  # more services (a portfolio)

    def endpoint(self, j: int) -> str:
        return local_endpoint(self.ports[j])

    def commands(self) -> dict[str, tuple[list[str], Path]]:
        """Every process, in start order: the routers (each after the ones it connects to), the extra services,
        then every site's services."""
        logs = self.out / "logs"
        cmds: dict[str, tuple[list[str], Path]] = {}
        for j in range(len(self.ports)):
            earlier = [self.endpoint(i) for i in range(j)]
            cmds[f"router-{j}"] = (router_command(self.endpoint(j), earlier), logs / f"router-{j}.log")
        cmds.update(self.extra)
        for site in self.sites:
            eps = [self.endpoint(j) for j in site.routers]
            for name, cmd in site_commands(site.opts, eps).items():
                cmds[f"{site.name}/{name}"] = (cmd, site.opts.out / "logs" / f"{name}.log")
        return cmds

    def run(self, **kw: Any) -> None:
        """Start it all, wait for every site to finish, stop it all (ServiceError on a failure)."""
        routers = {f"router-{j}" for j in range(len(self.ports))}
        run_processes(self.commands(), routers, self.timeout_s, router_loss_fatal=False, **kw)


def plan_mesh(base: UpOptions, config: Config, n_sites: int | None, sites_file: SitesFile | None,
              ports: list[int]) -> Mesh:
    """The mesh of a run: `ports` are the routers' (their count is the mesh's size); every site gets
    `OUT/<site>/` and its effective configuration written there (`config.json`, what its single-site run
    takes). Raises ConfigError (one line) for a request that does not add up."""
    if sites_file is not None:
        entries = list(sites_file.sites)
        if n_sites is not None and n_sites != len(entries):
            raise ConfigError(f"--sites {n_sites}: the sites file lists {len(entries)}")
    else:
        if n_sites is None:
            raise ConfigError("--sites N or --sites-file FILE")
        if not 1 <= n_sites <= MAX_SITES:
            raise ConfigError(f"--sites: between 1 and {MAX_SITES}")
        entries = [SiteEntry(name=f"site-{i}", seed=config.seed + i) for i in range(n_sites)]
    m = len(ports)
    sites = []
    for i, e in enumerate(entries):
        home = e.router if e.router is not None else i % m
        if home >= m:
            raise ConfigError(f"site {e.name!r}: router {home}, but the mesh has {m}")
        data = config.model_dump(mode="json")
        _merge(data, e.settings)
        case = e.case or base.case
        try:
            cfg = (parse_config(data) if e.settings else config).with_overrides(seed=e.seed, case=case.value)
            if e.evs is not None:
                cfg = cfg.with_fleet_size(e.evs)
        except ConfigError as exc:
            raise ConfigError(f"site {e.name!r}: settings: {exc}") from None
        out = base.out / e.name
        out.mkdir(parents=True, exist_ok=True)
        path = out / "config.json"
        path.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True) + "\n", encoding="utf-8")
        policy, model = (e.policy, e.model) if (e.policy or e.model) else (base.policy, base.model)
        opts = replace(base, case=case, policy=policy, model=model, out=out, seed=None, evs=None,
                       batch=base.batch if e.batch is None else e.batch, config=path, site=e.name, port=None)
        order = [home, *[j for j in range(m) if j != home]] if e.failover else [home]
        sites.append(MeshSite(opts, cfg, order))
    return Mesh(ports, sites, base.out, base.config, base.timeout_s)


def _merge(into: dict, more: dict) -> None:
    """Settings over a configuration dump, table by table."""
    for k, v in more.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v
