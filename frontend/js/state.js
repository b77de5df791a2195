// The signed-in user, shared by the shell and the pages. A module of its own, so that pages
// need not import the shell (app.js imports them).
export const state = { user: null };
