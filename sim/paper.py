"""The paper's published numbers (Pang et al., Table II at K = M = N = L = 5), for side-by-side
tables. Values: (estimation Tr(QP), control uᵀRu, state x̂ᵀQx̂, overall J)."""

TABLE2 = {
    "random+modified_lqr": (108.33, 1897136202, 6173988263, 8071124573),
    "random+lqr": (108.33, 8157.11, 43777.50, 52042.96),
    "random+td3_ctrl": (108.41, 58.61, 2337.41, 2504.43),
    "round_robin+modified_lqr": (134.69, 7451458.74, 32602309.72, 40053903.15),
    "round_robin+lqr": (134.69, 16212.59, 85268.12, 101615.40),
    "round_robin+td3_ctrl": (138.04, 81.81, 2902.85, 3122.71),
    "persistent+modified_lqr": (99.41, 16635697.50, 43613727.11, 60249524.02),
    "persistent+lqr": (99.41, 3671.22, 21092.08, 24862.72),
    "persistent+td3_ctrl": (98.18, 64.78, 1961.32, 2124.28),
    "csi_greedy+modified_lqr": (61.57, 15003542.91, 34940948.69, 49944553.17),
    "csi_greedy+lqr": (61.57, 5723.14, 27333.63, 33118.35),
    "csi_greedy+td3_ctrl": (61.26, 49.36, 1570.45, 1681.06),
    "aoi_greedy+modified_lqr": (60.77, 33229.38, 145388.50, 178678.67),
    "aoi_greedy+lqr": (60.77, 442.66, 2016.48, 2519.92),
    "aoi_greedy+td3_ctrl": (60.75, 80.18, 1060.44, 1201.36),
    "td3_prio+lqr": (76.15, 171.13, 1554.48, 1801.76),
    "td3_prio+modified_lqr": None,  # "not converge" in the paper
    "td3_prio+td3_ctrl": (67.23, 52.31, 1071.68, 1203.14),
    "single_td3_round": (222.08, 130.36, 5598.62, 5598.62),
    "single_td3_thresh": (116.73, 58.77, 1880.19, 2055.68),
    "single_td3_prio": (66.99, 58.02, 1130.82, 1255.82),
    "gca": (52.21, 46.34, 760.10, 858.65),
}
