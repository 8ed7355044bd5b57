"""Reference predictors scored beside EqDrive on the same scenes."""
