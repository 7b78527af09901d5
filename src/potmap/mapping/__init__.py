"""Large maps: kernel maps stored and queried by square tiles."""

from .tiles import TileInfo, TileStore

__all__ = ["TileInfo", "TileStore"]
