"""Multi-camera calibration from views of a board: detection, PnP, bundle adjustment, report.

    board.py     board specs and their OpenCV boards; feature ids and 3D points
    detect.py    tag detection with edge-based sub-pixel corner refinement
    bundle.py    joint bundle adjustment of cameras and board poses (Levenberg-Marquardt)
    solve.py     PnP per view, the first rig, adjustment, outliers, board-spec checks
    report.py    calibration/cameras.json, the per-camera table, the pictures
    stage.py     the `detect-board` and `calibrate` stages
    evaluate.py  errors against the sim's ground truth
"""
