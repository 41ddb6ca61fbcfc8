"""Online action planning (paper sections IV-C and IV-D): temporal ensembles and ProMPs.

Usage::

    from taskgraph_models.planning import ProMP, ProMPLibrary, TemporalEnsemble

    ens = TemporalEnsemble(P=10)  # ACT's k = 0.01, older predictions weighted higher
    lib = ProMPLibrary(n_dims=7).fit({"approach": [(T, Y), ...]})
    promp = lib.condition_on_target("approach", target_xyz, start_state=state)

See docs/promp.md.
"""

from taskgraph_models.planning.ensemble import ACT_K, TemporalEnsemble
from taskgraph_models.planning.library import (
    DEFAULT_CONDITIONING,
    LIBRARY_FORMAT_VERSION,
    LIBRARY_SIGMA_W,
    Conditioning,
    ProMPLibrary,
)
from taskgraph_models.planning.promp import PROMP_FORMAT_VERSION, ProMP

__all__ = [
    "ACT_K",
    "DEFAULT_CONDITIONING",
    "LIBRARY_FORMAT_VERSION",
    "LIBRARY_SIGMA_W",
    "PROMP_FORMAT_VERSION",
    "Conditioning",
    "ProMP",
    "ProMPLibrary",
    "TemporalEnsemble",
]
