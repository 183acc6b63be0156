"""Colours of faces and flowlines, shared by both render backends and the exports."""
import numpy as np

NAN_COLOR = (0.55, 0.55, 0.55)


def colormap(cmap):
    import matplotlib

    return matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap


def lightened(cmap, amount):
    from matplotlib.colors import ListedColormap

    colors = cmap(np.linspace(0, 1, 256))[:, :3]
    return ListedColormap(amount + (1 - amount) * colors, name=f"{cmap.name}_light")


def face_colors(face_values, cmap, clim):
    from matplotlib.colors import Normalize

    colors = np.empty((len(face_values), 3))
    finite = np.isfinite(face_values)
    colors[~finite] = NAN_COLOR
    colors[finite] = colormap(cmap)(Normalize(*clim)(face_values[finite]))[:, :3]
    return colors


def color_limits(face_values, clim=None):
    """The colour range used for ``face_values``: ``clim`` or the finite min and max.

    Returns
    -------
    (float, float)
        Widened around a constant function so the colour map stays defined.
    """
    if clim is not None:
        low, high = (float(c) for c in clim)
        if not low < high:
            raise ValueError(f"clim must be (low, high) with low < high, got {clim}")
        return low, high
    finite = face_values[np.isfinite(face_values)]
    if len(finite) == 0:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    if high - low <= 1e-12 * max(1.0, abs(high)):
        pad = 0.5 * max(1.0, abs(high))
        low, high = low - pad, high + pad
    return low, high


def line_colors(times, line_cmap, over_face_colors):
    """RGBA colour of each sample index along the lines.

    Parameters
    ----------
    times : (n,) ndarray
        Sample times scaled to [0, 1].
    line_cmap : str or matplotlib Colormap or None
        Ramp from start to end; None picks one that reads on the surface.
    over_face_colors : bool
        Whether the surface carries a colour map.

    Returns
    -------
    (n, 4) float ndarray
        With ``line_cmap=None``: over face colours, black fading in from nearly
        transparent at the seed (any hue would compete with the colour map);
        over the plain grey mesh, "magma" from black to orange, stopping short of
        its near-white end, which vanishes on grey.
    """
    if line_cmap is not None:
        return colormap(line_cmap)(times)
    if over_face_colors:
        rgba = np.zeros((len(times), 4))
        rgba[:, 3] = 0.12 + 0.88 * times
        return rgba
    return colormap("magma")(0.85 * times)
