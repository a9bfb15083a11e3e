"""Looks: other colours and lighting for the built-in world (a visual distribution shift).

A look changes only colours, never geometry: the world texture and the sky panorama are painted
with the same random noise, the same road, lines and curbs, in another palette, then lit by one
colour transform (desaturation, per-channel gain, gamma) baked into the painting, so a look
costs nothing per frame. "default" is the palette the training recordings were made with.
Use a look other than "default" on held-out tracks to ask whether a model learned the road or
the training world's colours (the "other graphics settings" shift a Unity user meets).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# the colour classes a look may repaint (RGB); names as in drive_server.sim.render
COLOUR_CLASSES = ("SKY_TOP", "SKY_HORIZON", "ASPHALT", "EDGE_STRIP", "YELLOW", "CURB_RED",
                  "CURB_WHITE", "DIRT", "SAND", "GRASS", "DISTANT", "HILL", "TREE", "TRUNK",
                  "HOOD", "HOOD_RIM")


@dataclass(frozen=True, eq=False)     # hashed by identity: the named looks are singletons
class Look:
    name: str
    colours: dict[str, tuple[int, int, int]] = field(default_factory=dict)   # RGB overrides
    saturation: float = 1.0        # 1 = unchanged, 0 = grey
    gain_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)   # brightness and tint
    gamma: float = 1.0             # > 1 darkens the mid-tones

    @property
    def is_identity(self) -> bool:
        return (not self.colours and self.saturation == 1.0 and self.gain_rgb == (1.0, 1.0, 1.0)
                and self.gamma == 1.0)

    def colour(self, cls: str, default: tuple[int, int, int]) -> tuple[int, int, int]:
        return self.colours.get(cls, default)

    def light_bgr(self, bgr: np.ndarray) -> np.ndarray:
        """The look's lighting applied to a BGR uint8 image (a copy; the input if identity)."""
        if self.saturation == 1.0 and self.gain_rgb == (1.0, 1.0, 1.0) and self.gamma == 1.0:
            return bgr
        f = bgr.astype(np.float32)
        if self.saturation != 1.0:
            grey = (0.114 * f[..., 0] + 0.587 * f[..., 1] + 0.299 * f[..., 2])[..., None]
            f = grey + self.saturation * (f - grey)
        f *= np.float32(self.gain_rgb[::-1])           # RGB gains -> BGR order
        if self.gamma != 1.0:
            f = 255.0 * np.power(np.clip(f, 0, 255) / 255.0, self.gamma)
        return np.clip(f + 0.5, 0, 255).astype(np.uint8)


LOOKS: dict[str, Look] = {
    "default": Look("default"),
    # grey sky, wet dark asphalt, greener grass and darker dirt, flat light
    "overcast": Look("overcast",
                     colours={"SKY_TOP": (140, 146, 156), "SKY_HORIZON": (188, 190, 194),
                              "ASPHALT": (70, 72, 76), "EDGE_STRIP": (118, 118, 116),
                              "DIRT": (132, 116, 88), "SAND": (150, 144, 112),
                              "GRASS": (88, 116, 64), "DISTANT": (112, 120, 94),
                              "HILL": (80, 96, 82)},
                     saturation=0.6, gain_rgb=(0.9, 0.9, 0.92)),
    # low orange sun: dark, warm, low contrast in the shadows
    "dusk": Look("dusk",
                 colours={"SKY_TOP": (58, 64, 120), "SKY_HORIZON": (236, 150, 96),
                          "ASPHALT": (92, 84, 88), "DIRT": (170, 128, 92),
                          "GRASS": (110, 104, 58), "SAND": (180, 146, 104)},
                 gain_rgb=(0.85, 0.62, 0.5), gamma=1.2),
    # pale concrete-like road on red desert soil, harsh light
    "desert": Look("desert",
                   colours={"ASPHALT": (140, 134, 126), "EDGE_STRIP": (176, 170, 160),
                            "DIRT": (176, 110, 70), "SAND": (206, 150, 96),
                            "GRASS": (170, 120, 74), "DISTANT": (190, 140, 96),
                            "HILL": (150, 100, 70), "TREE": (90, 96, 50)},
                   gain_rgb=(1.1, 1.05, 0.95)),
}


def get_look(look: str | Look | None) -> Look:
    """A Look from its name (None = default)."""
    if isinstance(look, Look):
        return look
    name = "default" if look is None else str(look)
    try:
        return LOOKS[name]
    except KeyError:
        raise ValueError(f"unknown look {name!r}; known: {', '.join(LOOKS)}") from None


__all__ = ["Look", "LOOKS", "get_look", "COLOUR_CLASSES"]
