// Undo and redo: the document before each edit (state.js snapshot()), and what the edit was.
const LIMIT = 500;

export class History {
  constructor() { this.done = []; this.undone = []; }

  // before an edit: the document as it was, and the edit's name ("add a vertex")
  push(snap, what) {
    this.done.push({ snap, what });
    if (this.done.length > LIMIT) this.done.shift();
    this.undone = [];
  }

  // the entry to restore, given the document now (kept for redo / undo), or null
  undo(now) {
    const e = this.done.pop();
    if (!e) return null;
    this.undone.push({ snap: now, what: e.what });
    return e;
  }

  redo(now) {
    const e = this.undone.pop();
    if (!e) return null;
    this.done.push({ snap: now, what: e.what });
    return e;
  }

  get canUndo() { return this.done.length > 0; }
  get canRedo() { return this.undone.length > 0; }
  get nextUndo() { return this.canUndo ? this.done[this.done.length - 1].what : null; }
  get nextRedo() { return this.canRedo ? this.undone[this.undone.length - 1].what : null; }
}
