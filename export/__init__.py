"""Export of the plant to standard FMUs (FMI 3.0 ME, and FMI 2.0 CS + ME)."""
