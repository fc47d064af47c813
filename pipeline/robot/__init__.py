"""The robot side: the session settings (:mod:`.session`), the stack's conventions and limits
(:mod:`.stack`, :mod:`.limits`, :mod:`.messages`, :mod:`.channels`) and the simulated robot
(:mod:`.simulate`, :mod:`.bag_writer`). The arm's kinematics and the estimators are kernels
(:mod:`pipeline.kernels.lbr`, :mod:`pipeline.kernels.estimator`); the conventions are described
in docs/method/robot.md."""
