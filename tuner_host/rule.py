"""The robustness rule every strategy, the reference and the tests keep (issue 13).

A tuning keeps it when, on the measured (or the exact) plant and on its variants: the nominal max |T|
is at most the target; with the load inertia and the coupling stiffness each at ``VARIANT_FACTORS``, one
at a time, every loop is Nyquist-stable and its max |T| within ``PEAKING_SLACK_DB`` of the target; the
integral is on with its corner at least ``MIN_INTEGRAL_SHARE`` of the crossover; no filter damping is
below ``MIN_FILTER_DAMPING``; above the crossover the filters lift the gain by at most
``MAX_FILTER_BOOST_DB``. ``evaluator.rule_violation`` reads it for a batch of designs.
"""

from __future__ import annotations

PEAKING_SLACK_DB = 1.0  # a varied plant may exceed the peaking target by this much
VARIANT_FACTORS = (0.8, 1.25)
"""Load inertia and coupling stiffness each at these factors, one at a time (4 plants)."""
MIN_INTEGRAL_SHARE = 0.1
"""The integral corner 1 / (2 pi Tn) is at least this share of the crossover frequency."""
MIN_FILTER_DAMPING = 0.1
"""No filter damping (DZ, DP, Dz, Dp) below this."""
MAX_FILTER_BOOST_DB = 0.1
"""Above the crossover the filter chain may not lift the controller's gain by more than this, dB
(a boost there props |T| up instead of widening the loop)."""
