"""The paper's published values of Tables 1-3 (mean, and std where it gives one), which the planar
tables show beside ours (:func:`t2s_tools.experiments.tables.aggregate`).
"""
from __future__ import annotations

# Per method, one value per column of the table (the paper protocol's conditions, in order).
_P1 = {'nominal': (0.0261, 0.0376), 'neural': (0.0221, 0.0339), 't2s_no_time': (0.0161, 0.0324),
       't2s_one_scale': (0.0229, 0.0274), 't2s': (0.0151, 0.0228)}
_P1_STD = {'nominal': (0.0058, 0.0056), 'neural': (0.0069, 0.0077), 't2s_no_time': (0.0059, 0.0010),
           't2s_one_scale': (0.0078, 0.0082), 't2s': (0.0059, 0.0066)}
_P2 = {  # (linear circle, linear figure8, periodic circle, periodic figure8)
    'nominal': (0.0264, 0.0263, 0.0408, 0.0377), 'neural': (0.0261, 0.0228, 0.0404, 0.0358),
    't2s': (0.0216, 0.0199, 0.0348, 0.0280)}
_P3 = {  # 6 periodic (A, T), polynomial, linear_step
    'nominal': (0.0194, 0.0201, 0.0376, 0.0395, 0.0562, 0.0620, 0.0294, 0.0375),
    'neural': (0.0209, 0.0210, 0.0339, 0.0405, 0.0418, 0.0653, 0.0231, 0.0266),
    't2s': (0.0163, 0.0191, 0.0228, 0.0322, 0.0297, 0.0453, 0.0179, 0.0204)}


def paper_value(table: str, column: int, method: str) -> tuple[float, float | None] | None:
    """The paper's (mean, std or None) for column index ``column`` of ``table``, if it has one."""
    if table == '1' and method in _P1:
        return _P1[method][column], _P1_STD[method][column]
    if table == '2' and method in _P2:
        return _P2[method][column], None
    if table == '3' and method in _P3:
        return _P3[method][column], None
    return None
