"""One module per experiment (fill, wheel, time scaling, testbed, triaxial), registered in
:mod:`regomech.experiments.registry`, and the study pipeline."""
