"""The bundled worked example."""

import numpy as np

from floorcal import worked_example


def test_worked_example_record():
    example = worked_example()
    assert example.frame == (176, 144)
    assert example.unit == "cm"
    np.testing.assert_array_equal(example.quad, [[44, -21], [44, 22], [198, -83], [182, 34]])
    np.testing.assert_array_equal(example.quad_text, [[86, -21], [86, 12], [240, -83], [224, 34]])
    # The text's vertices follow from its field-of-view measurements.
    fov = example.record["field_of_view_cm"]
    assert example.quad_text[0, 0] == fov["E"] + fov["F"] == fov["K"] + fov["L"]
    assert example.quad_text[3, 0] == fov["E"] + fov["F"] + fov["M"]
    assert example.quad_text[2, 0] == fov["N"]
    assert list(example.quad_text[:, 1]) == [-fov["C"], fov["D"], -fov["A"], fov["B"]]
    # The reconciled x is measured from K = 42 cm further forward.
    np.testing.assert_array_equal(example.quad_text[:, 0] - fov["K"], example.quad[:, 0])
    assert not example.quad.flags.writeable
