"""The caustics benchmark's error orders (`jaxcaustics.benchmarks.caustics._orders`) on rows of
known errors: the order of each method and refinement, denoised, smooth surfaces and suite."""

import numpy as np
import pytest

from jaxcaustics.benchmarks import caustics as bench


def _row(method, n, refine, default, errors, noise=0.0):
    per = {name: dict(caustic_error=e, reference_noise=noise) for name, e in errors.items()}
    return dict(method=method, n=n, r=256, refine=refine, default=default, per_surface=per)


def test_orders_per_method_and_refinement_from_denoised_errors():
    def errors(n, order, droplet_order):
        h = 64.0 / n
        return {"bump_weak": 0.04 * h**order, "bump": 0.08 * h**order, "sines": 0.02 * h**order,
                "droplet": 0.3 * h**droplet_order}

    rows = []
    for n in (64, 128, 256):
        rows.append(_row("box", n, 1, True, errors(n, 1.0, 1.0)))
        rows.append(_row("box", n, 1, False, errors(n, 5.0, 5.0)))  # doubled samples: left out
        rows.append(_row("box", n, 2, False, errors(n, 2.0, 2.0)))
    orders = bench._orders(rows, (64, 128, 256), (256,))
    by = {(o["method"], o["refine"], tuple(o["n"])): o for o in orders}
    assert set(by) == {(m, f, n) for m in ("box",) for f in (1, 2) for n in ((64, 128), (128, 256))}
    for n in ((64, 128), (128, 256)):
        assert by["box", 1, n]["smooth"] == pytest.approx(1.0) and by["box", 1, n]["suite"] == pytest.approx(1.0)
        assert by["box", 2, n]["smooth"] == pytest.approx(2.0) and by["box", 2, n]["suite"] == pytest.approx(2.0)


def test_orders_subtract_the_reference_noise_in_quadrature():
    noise = 0.03
    rows = [_row("triangles", n, 1, True, {"bump": float(np.hypot(0.4 * (64 / n) ** 2, noise))}, noise)
            for n in (64, 128)]
    (o,) = bench._orders(rows, (64, 128), (256,))
    assert o["smooth"] == pytest.approx(2.0) and o["suite"] == pytest.approx(2.0)


def test_surfaces_must_name_the_suite(tmp_path):
    """`args.surfaces` picks surfaces of the suite; an unknown name is refused, naming the
    argument and the choices, before any reference is traced."""
    import types

    args = types.SimpleNamespace(quick=True, out=str(tmp_path), surfaces=("bump", "no_such_surface"))
    with pytest.raises(ValueError, match=r"surfaces must name surfaces of the suite .*'bump'.*no_such_surface"):
        bench.main(args)
    assert not (tmp_path / "caustics_reference").exists()
