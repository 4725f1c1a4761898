"""The neural asset's training set: layout (writer/reader) and the ground-truth builder."""
