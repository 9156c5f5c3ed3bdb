"""Walking a jaxpr's equations, sub-jaxprs (scan, cond, while, pjit, remat) included:
for the tests that check a program's shape by deterministic proxies."""

from collections import Counter

import jax.extend


def subjaxprs(params):
    """The jaxprs among an equation's params."""
    for value in params.values():
        for x in value if isinstance(value, tuple | list) else (value,):
            if isinstance(x, jax.extend.core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jax.extend.core.Jaxpr):
                yield x


def eqns(jaxpr):
    """Every equation of `jaxpr` and of its sub-jaxprs, depth first."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in subjaxprs(eqn.params):
            yield from eqns(sub)


def primitives(jaxpr) -> Counter:
    """How often each primitive occurs in `jaxpr`, its sub-jaxprs included."""
    return Counter(eqn.primitive.name for eqn in eqns(jaxpr))
