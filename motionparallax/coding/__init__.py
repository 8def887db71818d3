"""Retina and sparse coder: views → Gaussian pyramid → patches → matching pursuit (thesis 2.2, 2.4.1). Pure torch."""
