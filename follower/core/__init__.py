"""Pure logic with no IO: types, controller C, safety fence, supervisor.

Nothing here imports anything else of ours, nor touches sockets, threads or files.
"""
