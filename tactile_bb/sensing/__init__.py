"""From whisker strain to contact reports: preprocessing, radial distance and
surface orientation classifiers, and the report comparing them with the paper."""

from tactile_bb.sensing.preprocess import butter_lowpass, check_signals, filtfilt, moving_average, smooth, window
from tactile_bb.sensing.radial import LinearFit, contact_features, fit_linear, peak_deflection

__all__ = ["butter_lowpass", "check_signals", "filtfilt", "moving_average", "smooth", "window", "LinearFit",
           "contact_features", "fit_linear", "peak_deflection"]
