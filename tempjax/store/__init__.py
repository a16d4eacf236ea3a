"""A chunked, appendable history store on zarr (v3), for histories larger than one process's memory.

A store is a zarr group (a local folder or any fsspec URL) holding routes; a route is one History,
chunked along the feature axis by blocks of whole local maps and along the visit axis by
`visit_chunk` visits, and grown one traversal at a time (see `tempjax.store.route`):

    store = tj.store.open("fleet.zarr", mode="a")
    route = store.create("robot-7", history)          # or store["robot-7"]
    route.append(visit_times, states, visited)        # one traversal
    block = route.read(maps=slice(0, 50))             # a History of maps 0..49
"""
from __future__ import annotations

from .._optional import require
from .route import DEFAULT_BLOCK_FEATURES, DEFAULT_VISIT_CHUNK, FORMAT_VERSION, Route

__all__ = ["Store", "Route", "open", "DEFAULT_BLOCK_FEATURES", "DEFAULT_VISIT_CHUNK"]

_MODES = ("r", "r+", "a", "w", "w-")
_MARKER = "tempjax_store"


class Store:
    """Routes kept in one zarr group; open one with `tempjax.store.open`."""

    def __init__(self, url, mode: str = "r", storage_options: dict | None = None):
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        zarr = require("zarr", "the history store")
        self.url = str(url)
        self.mode = mode
        self.storage_options = storage_options
        try:
            self._group = zarr.open_group(store=self.url, mode=mode,
                                          storage_options=storage_options)
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.url}: no tempjax store there (mode {mode!r} opens "
                                    "an existing store; 'a' or 'w' create one)") from None
        except (zarr.errors.ContainsArrayError, zarr.errors.ContainsGroupError,
                FileExistsError) as error:
            raise ValueError(f"{self.url}: cannot open with mode {mode!r} ({error})") from None
        attrs = self._group.attrs
        if _MARKER not in attrs:
            if mode == "r" or (mode == "r+" and len(list(self._group.keys()))):
                raise ValueError(f"{self.url}: a zarr group but not a tempjax store")
            attrs.update({_MARKER: FORMAT_VERSION})
        elif attrs[_MARKER] > FORMAT_VERSION:
            raise ValueError(f"{self.url}: written by a newer tempjax (format {attrs[_MARKER]})")

    @property
    def routes(self) -> list[str]:
        """The names of the routes, sorted."""
        return sorted(name for name, _ in self._group.groups())

    def __contains__(self, name) -> bool:
        return name in self.routes

    def __getitem__(self, name: str) -> Route:
        try:
            group = self._group[name] if isinstance(name, str) else None
        except KeyError:
            group = None
        if group is None or "num_steps" not in group.attrs:
            raise ValueError(f"{self.url}: no route {name!r} (routes: "
                             f"{', '.join(self.routes) or 'none'})")
        return Route(group, name, self.url, self.storage_options)

    def route(self, name: str | None = None) -> Route:
        """The route `name`, or the store's only route when `name` is None."""
        if name is not None:
            return self[name]
        routes = self.routes
        if len(routes) != 1:
            raise ValueError(f"{self.url} holds {len(routes)} routes "
                             f"({', '.join(routes) or 'none'}); name one")
        return self[routes[0]]

    def create(self, name: str, history, block_features: int = DEFAULT_BLOCK_FEATURES,
               visit_chunk: int = DEFAULT_VISIT_CHUNK, compress: bool = True) -> Route:
        """A new route `name` holding `history`: chunks of `block_features` slots of whole maps
        (more where one map is larger) by `visit_chunk` visits; `compress`: zstd for the states
        (about 4x smaller, reads about 2x slower on a local disk)."""
        if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
            raise ValueError(f"route name {name!r} must be a non-empty name without '/' that "
                             "does not start with '.'")
        if self.mode == "r":
            raise ValueError(f"{self.url} is open read-only (mode 'r')")
        if name in self:
            raise ValueError(f"{self.url}: route {name!r} exists already")
        return Route.create(self._group.create_group(name), name, history, block_features,
                            visit_chunk, self.url, self.storage_options, compress)

    def __repr__(self) -> str:
        return f"Store({self.url!r}, routes={self.routes})"


def open(url, mode: str = "r", storage_options: dict | None = None) -> Store:  # noqa: A001
    """The store at `url` (a folder or an fsspec URL such as s3://bucket/fleet.zarr).

    mode: 'r' read only, 'r+' read and write, 'a' create if absent, 'w' create (replacing), 'w-'
    create (failing if present). storage_options go to fsspec."""
    return Store(url, mode, storage_options)
