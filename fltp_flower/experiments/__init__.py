"""The paper's studies as one command each: `fltp experiment list | run STUDY | report STUDY`."""
