# A user's path: task.path=FILE.csv with rows x,y,z (m), tracked in order
name: csv
path: null
