"""The FaStage dome as data: light units and their polarizers, cameras, timing and the
illumination schedule, and pure functions from that description to Mitsuba scene dicts."""
from .dome import Dome, load_dome  # noqa: F401
