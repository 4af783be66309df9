"""Headless pictures: truth above prediction, coloured green (small) to red (large error)."""

import numpy as np

from sn.render import prediction_strip


def _strip(patches, shift):
    V, F = patches[2]
    truth = np.stack([V - [0, 0, 0.01 * k] for k in range(5)])
    return prediction_strip(truth, truth + shift, F, [f"frame +{k}" for k in (1, 10, 20, 30, 40)], error_scale=0.05)


def _reddish_and_greenish(image):
    bottom = image[image.shape[0] // 2 :, : int(0.88 * image.shape[1])].reshape(-1, 3).astype(int)
    r, g, b = bottom.T
    red = ((r > g + 60) & (r > b + 60)).sum()
    green = ((g > r + 30) & (g > b + 10)).sum()
    return red, green


def test_exact_prediction_is_green_and_a_wrong_one_red(patches):
    exact = _strip(patches, 0.0)
    wrong = _strip(patches, np.array([0.0, 0.0, 0.2]))
    assert exact.dtype == np.uint8 and exact.ndim == 3 and exact.shape[2] == 3 and exact.shape[1] > exact.shape[0]
    red, green = _reddish_and_greenish(exact)
    assert green > 1500 and red == 0
    red, green = _reddish_and_greenish(wrong)
    assert red > 1500 and green == 0


def _label_inside(image, what: str) -> None:
    ink = (image.astype(int).sum(2) < 600).any(0)  # columns of pixels with anything dark in them
    # The bar's label is the rightmost text; a margin of white follows it.
    assert ink[int(0.85 * len(ink)) :].any(), f"the colour bar is drawn ({what})"
    assert not ink[-4:].any(), f"the colour bar's label runs off the right edge ({what})"


def test_every_colour_bar_label_stays_inside_its_picture_at_any_width(patches):
    from sn.render import correspondence_panels, prediction_columns

    V, F = patches[2]
    truth = np.stack([V - [0, 0, 0.01 * k] for k in range(2)])
    for models in (2, 4):  # the report draws the models it has: three or five columns
        columns = [("Ground Truth", truth)] + [(f"model {k}", truth + 0.01 * k) for k in range(models)]
        image = prediction_columns(columns, truth, F, ["frame +1", "frame +10"], error_scale=0.04)
        _label_inside(image, f"{models + 1} columns")
    # A run that predicts fewer than 20 frames pictures two of them.
    strip = prediction_strip(truth, truth + 0.01, F, ["frame +1", "frame +10"], error_scale=0.05)
    _label_inside(strip, "a strip of two frames")
    labels = np.arange(len(V))
    panels = correspondence_panels((V, F), (V, F), labels, labels, np.zeros(len(V)))
    _label_inside(panels, "correspondence panels")


def test_the_error_per_frame_draws_each_model_as_a_coloured_line_above_its_level(patches):
    """A model at a constant error is a horizontal blue line, higher on the picture for a larger error
    (log scale); the no-learning rows are grey, so no blue comes from them."""
    from sn.render import error_per_frame

    contact = np.array([5, 6, 6, 7, 0, 50])  # the last two fall outside the 40 frames and are skipped

    def blue_rows(level):
        bounds = {"Zero motion, no learning": np.full(40, 100.0), "Free fall, no learning": np.full(40, 1e-4)}
        image = error_per_frame({**bounds, "model": np.full(40, level)}, contact, dashed=set(bounds))
        r, g, b = (image[..., k].astype(int) for k in range(3))
        rows = np.flatnonzero(((b > r + 80) & (b > g + 30)).sum(1) > 0.4 * image.shape[1])
        return image, rows

    image, low = blue_rows(0.01)
    _, high = blue_rows(1.0)
    assert image.shape[2] == 3 and len(low) and len(high)
    assert high.mean() < low.mean()  # image rows count down from the top
