"""Link impairment in user space: a pure, seeded model (``model``), its configuration
(``config``), an asyncio UDP proxy (``proxy``) and ``nf-sitl impair`` (``cli``).

This machine's kernel has no netem qdisc, so loss, delay, duplication, reordering and
corruption are applied by a proxy that sits between two UDP endpoints.
"""

from sitl.impair.config import ImpairConfig, from_table, parse_spec
from sitl.impair.model import Counters, Impairment
from sitl.impair.proxy import ImpairProxy

__all__ = ["Counters", "ImpairConfig", "ImpairProxy", "Impairment", "from_table", "parse_spec"]
