"""Identifiability mask (Eq. 6): every condition toggled on its own."""

import numpy as np
import pytest

from compliance.identification.mask import contact_fraction, identifiability_mask

M, N_AX = 5, 3
SIG_E = np.array([1e-5, 1e-5, 1e-4])
SIG_F = np.array([0.7, 0.4, 0.2])


def _passing():
    return dict(cond=np.full((M, N_AX), 10.0), e_t=np.full((M, N_AX), 1e-3), f_t=np.full((M, N_AX), 5.0),
                contact_frac=np.ones(M))


def _mask(**over):
    a = _passing() | over
    return identifiability_mask(a["cond"], a["e_t"], a["f_t"], a["contact_frac"], sigma_e=SIG_E, sigma_f=SIG_F)


def test_all_pass():
    assert _mask().mask.all()


@pytest.mark.parametrize(
    "field, value, term",
    [
        ("cond", 1e3, "cond_ok"),  # strict: cond < 1e3
        ("e_t", 1e-4, "e_ok"),  # equal to sigma_e on axis 2 (strict >); 1e-4 > 1e-5 on axes 0, 1
        ("f_t", -0.2, "f_ok"),  # |f| equal to sigma_f on axis 2
        ("contact_frac", 0.79, "contact"),
    ],
)
def test_each_condition_alone(field, value, term):
    a = _passing()
    row = 2
    if field == "contact_frac":
        a[field][row] = value
        expected = np.zeros((M, N_AX), bool)
        expected[row] = True
    else:
        a[field][row, 2] = value
        expected = np.zeros((M, N_AX), bool)
        expected[row, 2] = True
    im = identifiability_mask(a["cond"], a["e_t"], a["f_t"], a["contact_frac"], sigma_e=SIG_E, sigma_f=SIG_F)
    np.testing.assert_array_equal(~im.mask, expected)
    for name in ("cond_ok", "e_ok", "f_ok", "contact"):
        np.testing.assert_array_equal(~getattr(im, name), expected if name == term else np.zeros_like(expected))


def test_sign_of_e_and_f_does_not_matter():
    a = _passing()
    im = identifiability_mask(a["cond"], -a["e_t"], -a["f_t"], a["contact_frac"], sigma_e=SIG_E, sigma_f=SIG_F)
    assert im.mask.all()


def test_contact_fraction_matches_brute_force():
    rng = np.random.default_rng(0)
    fn = rng.uniform(0, 4, 1000)
    end = np.array([299, 333, 500, 999])
    frac = contact_fraction(fn, end, 300, contact_force=2.0)
    brute = [np.mean(fn[e - 299:e + 1] > 2.0) for e in end]
    np.testing.assert_allclose(frac, brute)
    with pytest.raises(ValueError, match="end_index"):
        contact_fraction(fn, np.array([100]), 300)


def test_validation():
    a = _passing()
    with pytest.raises(ValueError, match=r"e_t: expected shape \(5, 3\)"):
        identifiability_mask(a["cond"], a["e_t"][:, :2], a["f_t"], a["contact_frac"], sigma_e=SIG_E, sigma_f=SIG_F)
    with pytest.raises(ValueError, match="sigma_f"):
        identifiability_mask(a["cond"], a["e_t"], a["f_t"], a["contact_frac"], sigma_e=SIG_E, sigma_f=np.ones(2))
    with pytest.raises(ValueError, match="contact_frac"):
        identifiability_mask(a["cond"], a["e_t"], a["f_t"], np.ones(4), sigma_e=SIG_E, sigma_f=SIG_F)
