"""The direct numpy entry points give what the public functions give, bit for bit, for
the calls the per-frame paths make (einsum subscripts with ``out``, clip into ``out``,
concatenate and copyto with ``where``, vdot of a vector with itself)."""

from __future__ import annotations

import numpy as np

from mocapd import numpy_direct as nd


def test_einsum_matches_numpys():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(7, 3, 3)), rng.normal(size=(7, 3))
    for spec, args in (("nij,nj->ni", (a, b)), ("ij,ij->i", (b, b)),
                       ("nij,njk->nik", (a, a))):
        want = np.einsum(spec, *args)
        got = nd.einsum(spec, *args)
        np.testing.assert_array_equal(got, want)
        out = np.empty_like(want)
        nd.einsum(spec, *args, out=out)
        np.testing.assert_array_equal(out, want)


def test_clip_matches_numpys():
    x = np.array([-2.0, -1.0, 0.0, 0.5, 1.0, 3.0, np.nan])
    np.testing.assert_array_equal(nd.clip(x, -1.0, 1.0), np.clip(x, -1.0, 1.0))
    out = np.empty_like(x)
    nd.clip(x, 0.0, 1.0, out=out)
    np.testing.assert_array_equal(out, np.clip(x, 0.0, 1.0))


def test_concatenate_and_copyto_match_numpys():
    a, b = np.arange(6.0).reshape(2, 3), -np.arange(3.0).reshape(1, 3)
    np.testing.assert_array_equal(nd.concatenate((a, b)), np.concatenate((a, b)))
    np.testing.assert_array_equal(nd.concatenate((a, b), axis=0), np.concatenate((a, b)))
    dst, src = np.zeros(4), np.arange(4.0)
    where = np.array([True, False, True, False])
    nd.copyto(dst, src, where=where)
    np.testing.assert_array_equal(dst, [0.0, 0.0, 2.0, 0.0])


def test_vdot_matches_numpys_and_warns_of_nothing():
    import warnings

    rng = np.random.default_rng(5)
    for x in (rng.normal(size=300), np.array([1.0, np.inf, -np.inf]), np.array([np.nan, 1.0]),
              np.array([1e200, 1.0]), np.empty(0)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got = nd.vdot(x, x)
        want = np.vdot(x, x)
        assert got == want or (np.isnan(got) and np.isnan(want))
